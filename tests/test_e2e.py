"""End to end: photos -> reconstruct -> evaluate against ground truth, through the CLI."""

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import pair_estimates
from scipy.stats import spearmanr

from groupmatch.config import load_config
from groupmatch.evaluate import model_covisibility
from groupmatch.pipeline import run_pairs
from groupmatch.text import plural
from groupmatch_cli.main import main

pytestmark = pytest.mark.slow


def cli(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def evaluate(model, gt):
    return json.loads(cli("evaluate", model, "--gt", gt, "--json").output)


def remap_run(out: Path, scene: Path) -> dict:
    """The metrics of ``bench_match_threshold.remap``: the run in ``out`` verified and mapped
    again with its seed and threshold, against ``scene/gt``."""
    benchmarks = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if benchmarks not in sys.path:
        sys.path.insert(0, benchmarks)
    from bench_match_threshold import remap

    config = load_config(out / "config.yaml")
    return remap(out, scene, config.matcher.filter_threshold, seed=config.seed)[1]


@pytest.mark.parametrize("method", ["sift+nn", "disk+comatcher"])
def test_synthetic_scene(synth_scene, tmp_path, method):
    features, matcher = method.split("+")
    out = tmp_path / "out"
    args = ["reconstruct", synth_scene / "images", out, "--features", features, "--quiet"]
    # CoMatcher at 256 keypoints: matching 20 s instead of 47 s at 512 on 2 cores, the same
    # checks (20/20 registered, median rotation error 0.16 degrees, 163 of 190 pairs in passes)
    args += ["--matcher", matcher, "--max-keypoints", 256 if matcher == "comatcher" else 1024]
    cli(*args)
    metrics = evaluate(out / "sparse" / "0", synth_scene / "gt")
    assert metrics["registered"] >= 19
    assert metrics["rot_err_median_deg"] < 0.5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == metrics["registered"]
    assert set(summary["timings"]) >= {"features", "matching", "verification", "mapping"}
    assert set(summary["cpu_timings"]) == set(summary["timings"])
    assert summary["cpu_timings"]["features"] > 0
    assert summary["pairs"] > 0
    if matcher == "comatcher":
        assert_groupwise_ran(summary, out)
    # a rerun resumes: every stage is already done, the model is untouched (another mapper
    # redoes only mapping: test_reliability.py::test_changing_the_mapper_redoes_only_mapping)
    stamp = (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns
    cli(*args)
    assert (out / "sparse" / "0" / "images.bin").stat().st_mtime_ns == stamp


def assert_groupwise_ran(summary: dict, out, min_grouped: float = 0.7, min_pass_share=0.3):
    """Groups of two or more hold most images, and CoMatcher passes matched a good share of
    the pairs: fails when the groupwise path silently falls back to pairwise matching."""
    groups = json.loads((out / "groups.json").read_text())["groups"]
    grouped = sum(len(g) for g in groups if len(g) > 1)
    assert grouped >= min_grouped * summary["total"], groups
    assert sum(summary["group_sizes"].values()) == summary["groups"] == len(groups)
    assert summary["passes"] > 0
    assert summary["pass_pairs"] >= min_pass_share * summary["pairs"], summary
    assert (
        summary["intra_pairs"] + summary["pass_pairs"] + summary["pairwise_pairs"]
        == (summary["pairs"])
    )
    # the default pass gates (matcher.pass_min_overlap 0.1, pass_max_overlap 0.4): pairs the
    # estimate puts lower or higher are matched on their own
    _, passed = pair_estimates(out)
    assert len(passed) == summary["pass_pairs"], passed
    assert min(passed.values()) >= 0.1 and max(passed.values()) <= 0.4, passed


def test_fountain_sample_runs_groupwise(sample_fountain, tmp_path):
    """The demo's scene at 1024 keypoints: groups form on real photos and CoMatcher runs."""
    out = tmp_path / "out"
    camera = (sample_fountain / "camera.txt").read_text().strip()
    result = cli(
        "reconstruct",
        sample_fountain / "images",
        out,
        "--quiet",
        "--max-keypoints",
        1024,
        "--camera-model",
        "PINHOLE",
        "--camera-params",
        camera,
    )
    summary = json.loads((out / "summary.json").read_text())
    assert_groupwise_ran(summary, out)
    passes = plural(summary["passes"], "CoMatcher pass", "CoMatcher passes")
    assert f"{summary['pass_pairs']} in {passes}" in result.output
    metrics = evaluate(out / "sparse" / "0", sample_fountain / "gt")
    assert metrics["registered"] == 11
    assert metrics["rot_err_median_deg"] < 0.3
    # the benchmarks' verification and mapping again (bench_match_threshold.remap, the run's
    # seed) verifies its pairs in the run's directions, passes' sources after their target in
    # name order included, so it builds the run's own model
    names = (out / "images.txt").read_text().split()
    index = {n: i for i, n in enumerate(names)}
    assert any(index[a] > index[b] for a, b in run_pairs(out))
    again = remap_run(out, sample_fountain)
    keys = ("registered", "num_points3D", "mean_track_length", "rot_err_median_deg", "auc5")
    assert {k: again[k] for k in keys} == pytest.approx({k: metrics[k] for k in keys})
    # the overlap estimate against the D2-Net overlap of the model it led to
    estimate = np.load(out / "overlap.npy")
    reference = model_covisibility(out / "sparse" / "0", names)
    iu = np.triu_indices(len(names), 1)
    rho = spearmanr(estimate[iu], reference[iu]).statistic
    mae = np.abs(estimate[iu] - reference[iu]).mean()
    print(f"overlap vs model: spearman {rho:.3f}, mae {mae:.3f}")
    assert rho >= 0.9
    assert mae <= 0.12


def test_global_mapper(synth_scene, tmp_path):
    out = tmp_path / "out"
    args = ["reconstruct", synth_scene / "images", out, "--features", "sift", "--matcher", "nn"]
    cli(*args, "--mapper", "global", "--max-keypoints", 1024, "--quiet")
    metrics = evaluate(out / "sparse" / "0", synth_scene / "gt")
    assert metrics["registered"] >= 19
    assert metrics["rot_err_median_deg"] < 0.5
    assert "global_mapper.cc" in (out / "log.txt").read_text()  # GLOMAP's own log, captured


def _exif(make: str, model: str, focal_mm: float) -> bytes:
    """A JPEG APP1 segment whose EXIF gives a camera make, model and focal length."""
    strings = [make.encode() + b"\0", model.encode() + b"\0"]
    sub_at = 8 + 2 + 3 * 12 + 4  # IFD0: make, model, the Exif IFD's offset
    data_at = sub_at + 2 + 12 + 4  # the Exif IFD: the focal length
    entries, data = b"", b""
    for tag, text in zip((0x010F, 0x0110), strings, strict=True):
        entries += struct.pack("<HHII", tag, 2, len(text), data_at + len(data))
        data += text
    entries += struct.pack("<HHII", 0x8769, 4, 1, sub_at)
    focal = struct.pack("<HHII", 0x920A, 5, 1, data_at + len(data))
    data += struct.pack("<II", round(focal_mm * 100), 100)
    tiff = b"II*\0" + struct.pack("<IH", 8, 3) + entries + b"\0" * 4
    body = b"Exif\0\0" + tiff + struct.pack("<H", 1) + focal + b"\0" * 4 + data
    return b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body


def test_cameras_shared_by_size_and_exif_or_one_per_image(tmp_path):
    import cv2

    from groupmatch.colmap_db import make_cameras

    sizes = {"a.png": (160, 120), "b.png": (160, 120), "c.png": (120, 160)}
    for name, (w, h) in sizes.items():
        cv2.imwrite(str(tmp_path / name), np.zeros((h, w, 3), np.uint8))
    names = sorted(sizes)
    cameras, index = make_cameras(tmp_path, names, sizes, None)
    assert len(cameras) == 2 and index == {"a.png": 0, "b.png": 0, "c.png": 1}
    cameras, index = make_cameras(tmp_path, names, sizes, None, per_image=True)
    assert len(cameras) == 3 and sorted(index.values()) == [0, 1, 2]
    assert [cameras[index[n]].params[0] for n in names] == [192, 192, 192]  # 1.2 x longest side
    # one size and focal, two camera bodies (EXIF make and model): two cameras
    ok, jpeg = cv2.imencode(".jpg", np.zeros((120, 160, 3), np.uint8))
    bodies = {"d.jpg": "Cam A", "e.jpg": "Cam B", "f.jpg": "Cam A"}  # not in its sensor list
    for name, model in bodies.items():
        data = jpeg.tobytes()
        (tmp_path / name).write_bytes(data[:2] + _exif("Acme", model, 24.0) + data[2:])
    sizes = dict.fromkeys(bodies, (160, 120))
    cameras, index = make_cameras(tmp_path, sorted(bodies), sizes, None)
    assert len(cameras) == 2 and index == {"d.jpg": 0, "e.jpg": 1, "f.jpg": 0}
    # a body in COLMAP's sensor list: its EXIF focal (in pixels) is a prior, as COLMAP guesses it
    data = jpeg.tobytes()
    (tmp_path / "g.jpg").write_bytes(
        data[:2] + _exif("NIKON CORPORATION", "NIKON D70", 24.0) + data[2:]
    )
    guess = pycolmap.infer_camera_from_image(tmp_path / "g.jpg")
    assert guess.has_prior_focal_length
    cameras, _ = make_cameras(tmp_path, ["g.jpg"], {"g.jpg": (160, 120)}, None)
    assert cameras[0].has_prior_focal_length
    assert cameras[0].params[0] == pytest.approx(guess.mean_focal_length())
    # decoded at half the stored size: the focal halves
    cameras, _ = make_cameras(tmp_path, ["g.jpg"], {"g.jpg": (80, 60)}, None)
    assert cameras[0].params[0] == pytest.approx(guess.mean_focal_length() / 2)
    # the same name with new contents is read again, not taken from the last read
    (tmp_path / "g.jpg").write_bytes(data)
    cameras, _ = make_cameras(tmp_path, ["g.jpg"], {"g.jpg": (160, 120)}, None)
    assert not cameras[0].has_prior_focal_length and cameras[0].params[0] == 192


def test_per_image_cameras(synth_scene, tmp_path):
    """--camera-mode per-image (internet photos): every image its own camera, each refined on its
    own, where the same photos of one size and no EXIF share one camera by default."""
    out = tmp_path / "out"
    args = ["reconstruct", synth_scene / "images", out, "--features", "sift", "--matcher", "nn"]
    cli(*args, "--camera-mode", "per-image", "--max-keypoints", 1024, "--quiet")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len({im.camera_id for im in rec.images.values()}) == rec.num_reg_images() >= 18
    focals = [rec.cameras[im.camera_id].params[0] for im in rec.images.values()]
    assert len(set(np.round(focals, 3))) == len(focals)  # refined apart
    metrics = evaluate(out / "sparse" / "0", synth_scene / "gt")
    assert metrics["rot_err_median_deg"] < 1.0
    # the benchmarks' verification and mapping again (bench_match_threshold.remap, with the
    # run's seed) builds the run's own database, one camera per photo, so the same model
    again = remap_run(out, synth_scene)
    keys = ("registered", "num_points3D", "mean_track_length", "rot_err_median_deg", "auc5")
    assert {k: again[k] for k in keys} == pytest.approx({k: metrics[k] for k in keys})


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


def test_video_frames_with_sequential_pairs(tmp_path):
    """``--pairs sequential`` on a camera path that comes back to its start (one turn around
    the scene, 15 degrees a frame): every pair of the window, loop closures across the seam,
    groups of neighbouring frames, and every frame registered near the true poses."""
    from groupmatch.io import read_pairs
    from groupmatch.synthetic import synthesize

    n, window = 24, 2
    scene = tmp_path / "video"
    synthesize(scene, num_images=n, seed=3, size=(320, 240), spacing=15)
    out = tmp_path / "out"
    cli("reconstruct", scene / "images", out, "--pairs", "sequential", "--window", window,
        "--max-keypoints", 384, "--quiet")  # fmt: skip
    names = (out / "images.txt").read_text().split()
    pairs = {tuple(sorted(p)) for p in read_pairs(out / "pairs.txt")}
    assert {
        (names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + window + 1))
    } <= pairs
    truth = np.load(scene / "gt" / "covisibility.npy")
    seam = {(names[i], names[j]) for i in range(window) for j in range(n - window, n)}
    closing = {p for p in seam if truth[names.index(p[0]), names.index(p[1])] >= 0.3}
    assert len(closing) >= 2 and closing <= pairs  # the loop closes
    assert len(pairs) <= 10 * n  # the window and a few candidates a frame, not every pair
    summary = json.loads((out / "summary.json").read_text())
    # most of the window's neighbours are estimated over 0.4: LightGlue's alone (28% in passes)
    assert_groupwise_ran(summary, out, min_pass_share=0.2)
    for group in json.loads((out / "groups.json").read_text())["groups"]:
        frames = sorted(names.index(m) for m in group)
        span = min(frames[-1] - frames[0], n - (frames[-1] - frames[0]))
        assert span <= 2 * window, group  # neighbours on the path (across the seam too)
    metrics = evaluate(out / "sparse" / "0", scene / "gt")
    assert metrics["registered"] == n
    assert metrics["rot_err_median_deg"] < 0.5
