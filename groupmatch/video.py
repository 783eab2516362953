"""Frames of a video for reconstruction: ``extract_frames(video, out_dir, fps)`` writes::

    out_dir/00000.jpg ...   the sharpest frame of each 1/fps seconds of the video, in time
                            order (so name order is time order, as ``--pairs sequential``
                            reads it), JPEG quality 95, the video's orientation applied
    out_dir/frames.json     the files above: a folder holding any other file is refused,
                            and only these are ever replaced or removed by a rerun

Sharpness is the variance of the Laplacian of the frame in grey, at most 480 pixels a side:
of the frames of one interval, the one least blurred by motion. Times are the frames'
timestamps (variable frame rates too), or the index over the frame rate where there are none.
A rerun with the same settings leaves frames whose bytes are the same untouched (their times
too), so a reconstruction of the folder sees no photo replaced.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .errors import GroupmatchError
from .io import atomic_write, claim_folder, own_files

MANIFEST = "frames.json"
SHARPNESS_SIDE = 480  # frames are compared for blur at this size (the longest side)
CLAIM_AHEAD = 64  # frame names recorded in the manifest before they are written


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of a BGR frame in grey, at most ``SHARPNESS_SIDE`` a side."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    scale = SHARPNESS_SIDE / max(grey.shape)
    if scale < 1:
        size = (max(1, round(grey.shape[1] * scale)), max(1, round(grey.shape[0] * scale)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def undecodable(video: Path, why: str = "") -> GroupmatchError:
    return GroupmatchError(
        f"cannot decode {video} as a video: {why}convert it first (e.g. ffmpeg -i {video} "
        "-c:v libx264 video.mp4)"
    )


def open_video(video: Path) -> tuple[cv2.VideoCapture, float]:
    """The capture of ``video`` and its frame rate (30 where it records none); a one-line
    error for what is no video."""
    if not video.exists():
        raise GroupmatchError(f"video {video} does not exist: pass a video file")
    if video.is_dir():
        raise GroupmatchError(
            f"video {video} is a folder: pass a video file (a folder of photos is "
            "reconstructed as it is)"
        )
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        capture.release()
        raise undecodable(video)
    capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)  # a phone's rotation metadata applied
    rate = capture.get(cv2.CAP_PROP_FPS)
    return capture, float(rate) if np.isfinite(rate) and rate > 0 else 30.0


def extract_frames(
    video: Path | str,
    out_dir: Path | str,
    fps: float = 2.0,
    max_frames: int | None = None,
    progress: bool = True,
) -> list[Path]:
    """Write the sharpest frame of each ``1 / fps`` seconds of ``video`` into ``out_dir`` (the
    module docstring's layout), at most ``max_frames`` of them; returns their paths."""
    video, out_dir = Path(video), Path(out_dir)
    if not (np.isfinite(fps) and fps > 0):
        raise GroupmatchError(f"--fps must be a positive number of frames a second, got {fps}")
    if max_frames is not None and max_frames < 1:
        raise GroupmatchError(f"--max-frames must be at least 1, got {max_frames}")
    capture, rate = open_video(video)
    try:
        # an earlier run's frames stay until the end (those with the same bytes untouched)
        claimed = set(own_files(out_dir, MANIFEST) or ())
        if out_dir.exists():  # refused before decoding; a new folder waits for the first frame
            claim_folder(out_dir, sorted(claimed), MANIFEST, "frames", "the frames")
        written: list[Path] = []

        def write(frame: np.ndarray) -> None:
            name = f"{len(written):05d}.jpg"
            if name not in claimed:  # recorded before it is written: a cut-short run is ours
                claimed.update(f"{len(written) + k:05d}.jpg" for k in range(CLAIM_AHEAD))
                claim_folder(out_dir, sorted(claimed), MANIFEST, "frames", "the frames")
            ok, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:
                raise GroupmatchError(f"cannot encode frame {len(written)} of {video}")
            path = out_dir / name
            if not (path.is_file() and path.read_bytes() == data.tobytes()):
                atomic_write(path, data.tobytes())
            written.append(path)

        total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
        bar = tqdm(total=total, desc="frames", unit="frame", disable=not progress)
        best: tuple[float, np.ndarray] | None = None
        interval, index = 0, 0

        def room() -> bool:
            return max_frames is None or len(written) < max_frames

        while room():
            ok, frame = capture.read()
            if not ok:
                break
            # the frame's time: its timestamp (phones record variable frame rates), or its
            # index over the frame rate where the backend gives none
            msec = capture.get(cv2.CAP_PROP_POS_MSEC)
            seconds = msec / 1000 if msec > 0 or index == 0 else index / rate
            here = int(np.floor(seconds * fps + 1e-9))  # the interval of this frame
            if here != interval and best is not None:
                write(best[1])
                best = None
            interval = here
            score = sharpness(frame)
            if best is None or score > best[0]:
                best = (score, frame)
            index += 1
            bar.update()
        if best is not None and room():
            write(best[1])
        bar.close()
    finally:
        capture.release()
    if not written:
        raise undecodable(video, "no frame could be read; ")
    names = [p.name for p in written]
    claim_folder(out_dir, names, MANIFEST, "frames", "the frames")  # the frames written alone
    return written


__all__ = ["extract_frames", "sharpness"]
