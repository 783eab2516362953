"""Frames of a video (``groupmatch frames``): the sharpest frame of each interval, in time order,
in a folder that only the tool's own files may be replaced in."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from groupmatch.errors import GroupmatchError
from groupmatch.images import list_images
from groupmatch.video import MANIFEST, extract_frames, sharpness
from groupmatch_cli.main import main

RATE, COUNT, STEP = 10, 40, 5  # 4 s at 10 frames a second; at --fps 2 one frame of each 5


def sharp_index(window: int) -> int:
    """The one frame of each interval of STEP frames that is not blurred."""
    return STEP * window + window % STEP


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A pan across a texture, every frame blurred but one of each half second."""
    noise = np.random.default_rng(0).random((240, 560, 3)) * 255
    texture = cv2.GaussianBlur(noise.astype(np.uint8), (0, 0), 1.5)
    path = tmp_path_factory.mktemp("video") / "walk.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), RATE, (320, 240))
    sharp = {sharp_index(w) for w in range(COUNT // STEP)}
    for k in range(COUNT):
        frame = texture[:, 6 * k : 6 * k + 320].copy()
        writer.write(frame if k in sharp else cv2.GaussianBlur(frame, (0, 0), 2.5))
    writer.release()
    capture, decoded = cv2.VideoCapture(str(path)), []
    while (read := capture.read())[0]:
        decoded.append(read[1])
    assert len(decoded) == COUNT
    return path, decoded


def cli(*args, expect=0):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert result.exit_code == expect, result.output
    assert "Traceback" not in result.output
    return result


def nearest_frame(image: np.ndarray, decoded: list[np.ndarray]) -> int:
    return int(np.argmin([np.abs(image.astype(int) - d).mean() for d in decoded]))


def test_the_sharpest_frame_of_each_interval_in_time_order(video, tmp_path):
    path, decoded = video
    assert sharpness(decoded[sharp_index(1)]) > 2 * sharpness(decoded[sharp_index(1) + 1])
    out = tmp_path / "frames"
    written = extract_frames(path, out, fps=2, progress=False)
    names = [f"{k:05d}.jpg" for k in range(COUNT // STEP)]
    assert [p.name for p in written] == names
    assert list_images(out) == names  # name order is time order
    assert json.loads((out / MANIFEST).read_text())["files"] == names
    chosen = [nearest_frame(cv2.imread(str(p)), decoded) for p in written]
    assert chosen == [sharp_index(w) for w in range(COUNT // STEP)]
    # the same settings again: every frame's bytes are the same, so no file is touched
    times = [p.stat().st_mtime_ns for p in written]
    extract_frames(path, out, fps=2, progress=False)
    assert [p.stat().st_mtime_ns for p in written] == times
    # fewer frames a second: one of each second; the frames of the last run beyond are removed
    written = extract_frames(path, out, fps=1, progress=False)
    assert sorted(p.name for p in out.iterdir()) == [*names[:4], MANIFEST]
    chosen = [nearest_frame(cv2.imread(str(p)), decoded) for p in written]
    assert all(2 * STEP * w <= k < 2 * STEP * (w + 1) for w, k in enumerate(chosen))
    assert len(extract_frames(path, tmp_path / "three", max_frames=3, progress=False)) == 3


def test_the_command_and_its_errors(video, tmp_path):
    path, _ = video
    out = tmp_path / "frames"
    result = cli("frames", path, out, "--fps", 4, "--quiet")
    assert result.output.strip() == (
        f"16 frames of {path} in {out}: reconstruct them with groupmatch reconstruct {out} OUT "
        "--pairs sequential"
    )
    (out / "notes.txt").write_text("mine")
    before = sorted(p.name for p in out.iterdir())
    result = cli("frames", path, out, "--quiet", expect=2)
    assert result.output.strip().splitlines() == [
        f"error: {out} holds 1 file(s) that frames did not write, e.g. {out / 'notes.txt'}: "
        "choose a new or empty folder (nothing was changed)"
    ]
    assert sorted(p.name for p in out.iterdir()) == before
    text = tmp_path / "clip.mp4"
    text.write_text("not a video")
    for given, message in [
        (text, f"cannot decode {text} as a video: convert it first (e.g. ffmpeg -i {text} "),
        (tmp_path / "none.mp4", f"video {tmp_path / 'none.mp4'} does not exist"),
        (tmp_path, f"video {tmp_path} is a folder: pass a video file"),
    ]:
        result = cli("frames", given, tmp_path / "new", "--quiet", expect=2)
        assert result.output.strip().startswith(f"error: {message}")
        assert len(result.output.strip().splitlines()) == 1
        assert not (tmp_path / "new").exists()
    with pytest.raises(GroupmatchError, match="--fps must be a positive number"):
        extract_frames(path, tmp_path / "new", fps=0)


def test_an_edited_manifest_removes_nothing_outside_the_folder(video, tmp_path):
    path, _ = video
    out = tmp_path / "frames"
    extract_frames(path, out, fps=1, progress=False)
    precious = tmp_path / "precious.txt"
    precious.write_text("mine")
    listed = json.loads((out / MANIFEST).read_text())["files"]
    (out / MANIFEST).write_text(json.dumps({"files": [*listed, "../precious.txt"]}))
    assert len(extract_frames(path, out, fps=1, progress=False)) == 4
    assert precious.read_text() == "mine"
