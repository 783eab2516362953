"""End to end: photos -> reconstruct -> evaluate against ground truth, through the CLI."""

import json

import pycolmap
import pytest
from click.testing import CliRunner
from groupmatch_cli.main import main

pytestmark = pytest.mark.slow


def cli(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def evaluate(model, gt):
    return json.loads(cli("evaluate", model, "--gt", gt, "--json").output)


@pytest.mark.parametrize("method", ["sift+nn", "disk+comatcher"])
def test_synthetic_scene(synth_scene, tmp_path, method):
    features, matcher = method.split("+")
    out = tmp_path / "out"
    args = ["reconstruct", synth_scene / "images", out, "--features", features, "--quiet"]
    args += ["--matcher", matcher]
    cli(*args, "--max-keypoints", 1024)
    metrics = evaluate(out / "sparse" / "0", synth_scene / "gt")
    assert metrics["registered"] >= 19
    assert metrics["rot_err_median_deg"] < 0.5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == metrics["registered"]
    assert set(summary["timings"]) >= {"features", "matching", "verification", "mapping"}
    assert summary["pairs"] > 0
    # a rerun resumes: every stage is already done, the model is untouched
    stamp = (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns
    cli(*args, "--max-keypoints", 1024)
    assert (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns == stamp
    # another mapper: only mapping is redone
    features_stamp = (out / "features.h5").stat().st_mtime_ns
    cli(*args, "--max-keypoints", 1024, "--mapper", "global")
    log = (out / "log.txt").read_text()
    assert "settings changed (mapping.mapper): redoing mapping\n" in log
    assert (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns != stamp
    assert (out / "features.h5").stat().st_mtime_ns == features_stamp


def test_global_mapper(synth_scene, tmp_path):
    out = tmp_path / "out"
    args = ["reconstruct", synth_scene / "images", out, "--features", "sift", "--matcher", "nn"]
    cli(*args, "--mapper", "global", "--max-keypoints", 1024, "--quiet")
    metrics = evaluate(out / "sparse" / "0", synth_scene / "gt")
    assert metrics["registered"] >= 19
    assert metrics["rot_err_median_deg"] < 0.5
    assert "global_mapper.cc" in (out / "log.txt").read_text()  # GLOMAP's own log, captured


def test_fountain_with_true_intrinsics(fountain, tmp_path):
    gt = pycolmap.Reconstruction(str(fountain / "gt"))
    cam = next(iter(gt.cameras.values()))
    out = tmp_path / "out"
    cli(
        "reconstruct",
        fountain / "images",
        out,
        "--features",
        "sift",
        "--matcher",
        "nn",
        "--quiet",
        "--resize-max",
        1024,
        "--max-keypoints",
        2048,
        "--camera-model",
        "PINHOLE",
        "--camera-params",
        ",".join(map(str, cam.params)),
    )
    metrics = evaluate(out / "sparse" / "0", fountain / "gt")
    assert metrics["registered"] == 11
    assert metrics["rot_err_median_deg"] < 0.5
    assert metrics["auc5"] > 60
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    # the known camera stays fixed
    assert list(next(iter(rec.cameras.values())).params) == pytest.approx(list(cam.params))
