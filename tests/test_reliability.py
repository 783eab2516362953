"""Whole runs on awkward inputs: one or two images, a textureless photo, unrelated parts, reruns
that must not touch the user's files."""

import hashlib
import json
import shutil

import cv2
import numpy as np
import pycolmap
import pytest
from conftest import pair_estimates

import groupmatch
from groupmatch.errors import GroupmatchError
from groupmatch.pipeline import many_cameras_advice

pytestmark = pytest.mark.slow

FAST = {"features": {"type": "sift", "max_keypoints": 1024}, "matcher": {"type": "nn"}}


def _config(**extra):
    return groupmatch.load_config(None, {**FAST, **extra})


def _snapshot(folder):
    return {p: hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("parts")
    images = root / "images"
    images.mkdir()
    for part, seed in (("a", 11), ("b", 12)):
        scene = groupmatch.synthesize(root / part, num_images=6, seed=seed, size=(320, 240))
        for src in sorted((scene / "images").iterdir()):
            shutil.copy(src, images / f"{part}_{src.name}")
    return images


def test_single_image_is_an_error(tmp_path, synth_scene):
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(synth_scene / "images" / "000.png", images)
    with pytest.raises(GroupmatchError, match="needs at least two images"):
        groupmatch.reconstruct(images, tmp_path / "out", _config(), progress=False)


def test_two_images(tmp_path, synth_scene):
    # cameras 30 degrees apart: COLMAP's mapper wants a wide enough initial pair
    images = tmp_path / "images"
    images.mkdir()
    for name in ("004.png", "007.png"):
        shutil.copy(synth_scene / "images" / name, images)
    summary = groupmatch.reconstruct(images, tmp_path / "out", _config(), progress=False)
    assert summary["registered"] == 2 and summary["pairs"] == 1


def test_textureless_image_does_not_stop_the_run(tmp_path, synth_scene):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("004.png", "005.png", "006.png"):
        shutil.copy(synth_scene / "images" / name, images)
    cv2.imwrite(str(images / "blank.png"), np.full((480, 640, 3), 90, np.uint8))
    summary = groupmatch.reconstruct(images, tmp_path / "out", _config(), progress=False)
    assert summary["total"] == 4 and summary["registered"] == 3


def test_unrelated_parts_give_several_models(tmp_path, two_scenes):
    before = _snapshot(two_scenes)
    summary = groupmatch.reconstruct(two_scenes, tmp_path / "out", _config(), progress=False)
    assert summary["num_models"] >= 2, summary
    assert sum(summary["models"]) >= 10
    seen = set()
    for k in range(summary["num_models"]):
        model = pycolmap.Reconstruction(tmp_path / "out" / "sparse" / str(k))
        names = {model.images[i].name for i in model.reg_image_ids()}
        assert not names & seen, k  # each model holds images no other model holds
        seen |= names
    written = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert written["models"] == summary["models"]
    assert _snapshot(two_scenes) == before  # the input folder is never written to


def test_overwrite_removes_only_groupmatch_files(tmp_path, synth_scene):
    images = tmp_path / "images"
    images.mkdir()
    for name in ("004.png", "005.png", "006.png"):
        shutil.copy(synth_scene / "images" / name, images)
    out = tmp_path / "out"
    groupmatch.reconstruct(images, out, _config(), progress=False)
    (out / "my notes.txt").write_text("mine")
    (out / "mine").mkdir()
    other = _config(seed=1)
    groupmatch.reconstruct(images, out, other, progress=False)  # redoes what the seed changes
    assert (out / "my notes.txt").read_text() == "mine" and (out / "mine").is_dir()
    groupmatch.reconstruct(images, out, other, overwrite=True, progress=False)
    assert (out / "my notes.txt").read_text() == "mine" and (out / "mine").is_dir()
    assert json.loads((out / "summary.json").read_text())["registered"] == 3


# Resume per stage: a rerun with other settings redoes only the stages that depend on them.


@pytest.fixture(scope="module")
def eight_images(tmp_path_factory):
    # with DISK 256 its groups are of 3, 2 and 1 images (some connecting to do)
    scene = groupmatch.synthesize(
        tmp_path_factory.mktemp("stages") / "scene", num_images=8, seed=1, size=(320, 240)
    )
    return scene / "images"


KEPT = ("features.h5", "overlap.npy", "pairs.txt", "groups.json", "tracks.h5", "matches.h5")


def _stamps(out):
    """Bytes and mtime of the files that must stay untouched, and the database's content."""
    import sqlite3

    stamps = {
        name: (hashlib.md5((out / name).read_bytes()).hexdigest(), (out / name).stat().st_mtime_ns)
        for name in KEPT
        if (out / name).exists()
    }
    with sqlite3.connect(out / "database.db") as db:
        stamps["database.db"] = "\n".join(db.iterdump())
    return stamps


def _config_of(settings):
    return groupmatch.load_config(None, settings)


def _log(out):
    return (out / "log.txt").read_text()


def _timings(out):
    return json.loads((out / "summary.json").read_text())["timings"]


def _matched_alone(out, keys) -> bool:
    """Every pair of ``keys`` (either order) is in matches.h5 with no context: on its own."""
    from groupmatch.io import pair_contexts

    contexts = pair_contexts(out / "matches.h5")
    flipped = {"/".join(k.split("/")[::-1]): c for k, c in contexts.items()}
    return all({**flipped, **contexts}.get(k, "absent") is None for k in keys)


def test_pass_gates_match_the_pairs_outside_them_pairwise(eight_images, tmp_path, one_thread):
    """matcher.pass_min_overlap / pass_max_overlap: pass pairs that the overlap estimate gives
    less / more leave the passes for LightGlue on their own (matches.h5: no pass context); the
    groups' tracks stay."""
    settings = {"features": {"type": "disk", "max_keypoints": 256}}
    out = tmp_path / "out"
    off = {"pass_min_overlap": 0.0, "pass_max_overlap": 1.0}  # the defaults: 0.1 and 0.4
    ungated = {**settings, "matcher": off}
    before = groupmatch.reconstruct(eight_images, out, _config_of(ungated), progress=False)
    estimate, passed = pair_estimates(out)
    values = sorted(set(passed.values()))
    assert len(passed) >= 4 and len(values) >= 2, passed
    threshold = float(values[len(values) // 2])  # some pass pairs under it, some above
    stamps = _stamps(out)
    gated = {**settings, "matcher": {**off, "pass_min_overlap": threshold}}
    after = groupmatch.reconstruct(eight_images, out, _config_of(gated), progress=False)
    # matching's matches.h5 holds connecting's pairs too, so both are redone; the same tracks
    redone = "connecting, matching, verification, mapping"
    assert f"settings changed (matcher.pass_min_overlap): redoing {redone}\n" in _log(out)
    assert _stamps(out)["tracks.h5"][0] == stamps["tracks.h5"][0]
    now_passed = pair_estimates(out)[1]
    left = {k for k, v in passed.items() if v < threshold}
    assert left and all(estimate[k] >= threshold for k in now_passed)
    assert _matched_alone(out, left)
    # others may leave too: a pass left with one source is a pairwise match
    assert after["pass_pairs"] == len(now_passed) <= before["pass_pairs"] - len(left)
    assert after["intra_pairs"] == before["intra_pairs"] and after["pairs"] == before["pairs"]
    assert after["pairwise_pairs"] == before["pairs"] - before["intra_pairs"] - len(now_passed)
    assert after["registered"] == 8
    # matcher.pass_max_overlap: those it gives more than the threshold leave the passes instead
    capped = {**settings, "matcher": {**off, "pass_max_overlap": threshold}}
    third = groupmatch.reconstruct(eight_images, out, _config_of(capped), progress=False)
    changed = "matcher.pass_max_overlap, matcher.pass_min_overlap"
    assert f"settings changed ({changed}): redoing {redone}\n" in _log(out)
    now_passed = pair_estimates(out)[1]
    easy = {k for k, v in passed.items() if v > threshold}
    assert easy and now_passed and all(estimate[k] <= threshold for k in now_passed)
    assert _matched_alone(out, easy)
    assert third["pass_pairs"] == len(now_passed) <= before["pass_pairs"] - len(easy)
    assert third["registered"] == 8
    assert "as internet photos have" not in _log(out)  # one camera: no advice to match pairwise
    bad = {**settings, "matcher": {"pass_min_overlap": 1.5}}
    with pytest.raises(
        GroupmatchError, match=r"matcher.pass_min_overlap must be in \[0, 1\], got 1.5"
    ):
        groupmatch.reconstruct(eight_images, out, _config_of(bad), progress=False)
    bad = {**settings, "matcher": {"pass_max_overlap": 0.05}}  # under the default 0.1
    message = r"matcher.pass_max_overlap must be above matcher.pass_min_overlap \(0.1\) and at"
    with pytest.raises(GroupmatchError, match=message + r" most 1, got 0.05"):
        groupmatch.reconstruct(eight_images, out, _config_of(bad), progress=False)


def test_one_camera_per_photo_gets_the_advice_to_match_pairwise(eight_images, tmp_path, one_thread):
    """A groupwise run on what looks like internet photos says, once, that pairwise matching
    does as well there for less (pipeline.many_cameras_advice; the one-camera runs above do
    not)."""
    settings = {"features": {"type": "disk", "max_keypoints": 256}, "camera": {"mode": "per_image"}}
    out = tmp_path / "out"
    summary = groupmatch.reconstruct(eight_images, out, _config_of(settings), progress=False)
    advice = many_cameras_advice(8, 8, True)
    assert advice.startswith("one camera per photo for 8 photos, as internet photos have")
    assert _log(out).count(advice + "\n") == 1 and summary["registered"] == 8


@pytest.mark.parametrize("method", ["sift+nn", "disk+comatcher"])
def test_changing_the_mapper_redoes_only_mapping(eight_images, tmp_path, one_thread, method):
    features, matcher = method.split("+")
    settings = {"features": {"type": features, "max_keypoints": 256}, "matcher": {"type": matcher}}
    out = tmp_path / "out"
    groupmatch.reconstruct(
        eight_images, out, groupmatch.load_config(None, settings), progress=False
    )
    before, times = _stamps(out), _timings(out)
    assert ("groups.json" in before) == ("tracks.h5" in before) == (matcher == "comatcher")
    other = groupmatch.load_config(None, {**settings, "mapping": {"mapper": "global"}})
    summary = groupmatch.reconstruct(eight_images, out, other, progress=False)
    assert "settings changed (mapping.mapper): redoing mapping\n" in _log(out)
    assert _stamps(out) == before  # features, overlap, matches: same bytes, same mtime
    assert summary["registered"] == 8
    assert "global_mapper.cc" in (out / "log.txt").read_text()
    # summary.json keeps the time of each stage from the run that computed it
    again = _timings(out)
    assert set(again) == set(times)
    assert {k: v for k, v in again.items() if k != "mapping"} == {
        k: v for k, v in times.items() if k != "mapping"
    }
    assert times["features"] > 0.05
    if matcher == "comatcher":  # matches.h5 deleted, tracks.h5 kept: connecting is redone
        (out / "matches.h5").unlink()
        summary = groupmatch.reconstruct(eight_images, out, other, progress=False)
        assert "matches.h5 is missing: redoing connecting, matching, verification, mapping" in (
            _log(out)
        )
        assert summary["registered"] == 8
        assert hashlib.md5((out / "matches.h5").read_bytes()).hexdigest() == before["matches.h5"][0]
        # to LightGlue and back: matches.h5 held connecting's matches too, so both are redone
        lightglue = {**settings, "matcher": {"type": "lightglue"}}
        groupmatch.reconstruct(eight_images, out, _config_of(lightglue), progress=False)
        # the shipped CoMatcher file's digest goes too
        changed = "matcher.type, matcher.weights_sha1"
        assert f"settings changed ({changed}): redoing matching, verification, mapping\n" in (
            _log(out)
        )
        summary = groupmatch.reconstruct(eight_images, out, other, progress=False)
        assert (
            f"settings changed ({changed}): redoing connecting, matching, verification, "
            "mapping\n" in _log(out)
        )
        assert summary["registered"] == 8
        assert hashlib.md5((out / "matches.h5").read_bytes()).hexdigest() == before["matches.h5"][0]


def test_changing_features_redoes_every_later_stage(eight_images, tmp_path):
    out = tmp_path / "out"
    groupmatch.reconstruct(eight_images, out, _config(), progress=False)
    before = _stamps(out)
    other = groupmatch.load_config(
        None, {**FAST, "features": {"type": "sift", "max_keypoints": 300}}
    )
    groupmatch.reconstruct(eight_images, out, other, progress=False)
    assert (
        "settings changed (features.max_keypoints): redoing features, overlap, matching, "
        "verification, mapping\n" in _log(out)
    )
    after = _stamps(out)
    assert all(after[name] != before[name] for name in ("features.h5", "matches.h5"))
    from groupmatch.io import read_features

    assert len(read_features(out / "features.h5", "000.png")["keypoints"]) <= 300


def test_an_older_out_without_stage_records_resumes(eight_images, tmp_path):
    # an OUT written before stages.json: its config.yaml says what its files were made with
    out = tmp_path / "out"
    groupmatch.reconstruct(eight_images, out, _config(), progress=False)
    (out / "stages.json").unlink()
    before = _stamps(out)
    groupmatch.reconstruct(eight_images, out, _config(), progress=False)
    assert _stamps(out) == before
    groupmatch.reconstruct(eight_images, out, _config(mapping={"mapper": "global"}), progress=False)
    assert "settings changed (mapping.mapper): redoing mapping\n" in _log(out)
    assert _stamps(out) == before


def test_single_stage_commands_keep_out_consistent(eight_images, tmp_path):
    from click.testing import CliRunner

    from groupmatch_cli.main import main

    def cli(*args):
        result = CliRunner().invoke(main, [str(a) for a in args])
        assert "Traceback" not in result.output
        return result

    out = tmp_path / "out"
    flags = ["--features", "sift", "--matcher", "nn", "--max-keypoints", 512, "--quiet"]
    assert cli("reconstruct", eight_images, out, *flags).exit_code == 0
    before, pairs = _stamps(out), (out / "pairs.txt").read_text()
    files = sorted(p.name for p in out.iterdir())
    # other settings than the run's: refused, nothing touched
    refused = [
        ("overlap", out, "--min-overlap", 0.5),
        ("extract", eight_images, out, "--features", "sift", "--max-keypoints", 256),
        ("extract", eight_images, out),  # DISK, not the run's SIFT
    ]
    for args in refused:
        result = cli(*args)
        assert result.exit_code == 2, args
        stage = "overlap" if args[0] == "overlap" else "features"
        key = "pairs.min_overlap" if stage == "overlap" else "features."
        line = result.output.strip().splitlines()[-1]
        assert line.startswith(f"error: {out}: settings changed ({key}"), line
        assert f"so its {stage} cannot be kept: pass --overwrite to redo {stage}" in line
    fewer = tmp_path / "fewer"  # other images than the run's
    fewer.mkdir()
    for image in sorted(eight_images.iterdir())[:-1]:
        shutil.copy(image, fewer)
    result = cli("extract", fewer, out, "--features", "sift", "--max-keypoints", 512)
    assert result.exit_code == 2
    assert f"error: {out}: the images changed, so its overlap cannot be kept" in result.output
    assert _stamps(out) == before and sorted(p.name for p in out.iterdir()) == files
    # the same settings: nothing to do, nothing touched
    assert cli("overlap", out).exit_code == 0
    assert (
        cli("extract", eight_images, out, "--features", "sift", "--max-keypoints", 512).exit_code
        == 0
    )
    assert _stamps(out) == before
    # --overwrite redoes the stage and removes the files computed from it
    result = cli("overlap", out, "--min-overlap", 0.5, "--overwrite")
    assert result.exit_code == 0, result.output
    for gone in ("matches.h5", "database.db", "sparse", "summary.json", "report.html"):
        assert not (out / gone).exists(), gone
    # a rerun with the run's settings redoes overlap and what follows: the files agree again
    result = cli("reconstruct", eight_images, out, *flags[:-1])
    assert result.exit_code == 0, result.output
    assert "settings changed (pairs.min_overlap): redoing overlap, matching" in result.output
    assert (out / "pairs.txt").read_text() == pairs
    assert (out / "features.h5").stat().st_mtime_ns == before["features.h5"][1]
    # a run's groups.json written by `group` with other settings needs --overwrite too
    group = ["group", "--overlap", out / "overlap.npy", "--names", out / "images.txt"]
    group += ["--symmetrize", "max", "-o", out / "groups.json"]
    assert cli(*group).exit_code == 0  # no groups yet: written and recorded
    result = cli(*group, "--theta-min", 0.2)
    assert result.exit_code == 2
    assert "settings changed (grouping.theta_min), so its grouping cannot be kept" in result.output
    assert cli(*group, "--theta-min", 0.2, "--overwrite").exit_code == 0
    assert not (out / "sparse").exists() and (out / "features.h5").exists()


def test_many_cameras_advise_pairwise_matching():
    """Internet photos (one camera per photo, or many cameras) get the advice to match
    pairwise; a capture with one or a few cameras does not."""
    assert many_cameras_advice(135, 120, False) == (
        "120 cameras for 135 photos, as internet photos have: on such collections the groupwise "
        "default is not ahead of pairwise matching today (a statue: AUC@5 28.6 against 28.1 over "
        "three seeds, each method's seeds ranging 19-34, docs/benchmarks.md); --matcher lightglue "
        "does as well for less matching time"
    )
    assert many_cameras_advice(12, 1, True).startswith("one camera per photo for 12 photos,")
    assert many_cameras_advice(20, 5, False) is not None  # 5 cameras, one per 4 photos
    assert many_cameras_advice(21, 5, False) is None  # a few phones around one object
    assert many_cameras_advice(8, 4, False) is None  # fewer than 5 cameras
    assert many_cameras_advice(300, 1, False) is None  # one camera: a capture or a video
