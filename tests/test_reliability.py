"""Whole runs on awkward inputs: one or two images, a textureless photo, unrelated parts, reruns
that must not touch the user's files."""

import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest

import groupmatch
from groupmatch.errors import GroupmatchError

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
    for k in range(summary["num_models"]):
        assert (tmp_path / "out" / "sparse" / str(k) / "images.bin").exists()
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
    with pytest.raises(GroupmatchError, match="seed differ"):
        groupmatch.reconstruct(images, out, other, progress=False)
    groupmatch.reconstruct(images, out, other, overwrite=True, progress=False)
    assert (out / "my notes.txt").read_text() == "mine" and (out / "mine").is_dir()
    assert json.loads((out / "summary.json").read_text())["registered"] == 3
