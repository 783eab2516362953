"""Synthetic textured scenes with exact ground truth (poses, intrinsics, depth, co-visibility).

``synthesize(out_dir)`` writes::

    out_dir/images/000.png ...    8-bit RGB, sorted names = camera order
    out_dir/depth/000.npy ...     (H, W) float32 z-depth of the ray through each pixel centre
    out_dir/gt/cameras.txt        COLMAP text model: one shared PINHOLE camera,
    out_dir/gt/images.txt         true cam_from_world poses,
    out_dir/gt/points3D.txt       no points
    out_dir/gt/overlap.npy        (N, N) float32, O[i, j] = fraction of image i's pixels visible
                                  in image j (rows/cols in sorted name order; not symmetric)
    out_dir/gt/covisibility.npy   (N, N) float32, the D2-Net overlap of the same surface samples:
                                  shared over the smaller image's samples seen by another view
                                  (symmetric; the scale of the overlap stage and of grouping)
    out_dir/synth.json            the files above: a folder holding any other file is refused,
                                  and only these are ever replaced or removed by a rerun

The scene is a closed room, so every pixel has a finite depth. The same arguments give
byte-identical files.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import GroupmatchError
from ..io import claim_folder
from .geometry import (
    covisibility_from_counts,
    load_ground_truth,
    pixel_overlap,
    visibility_counts,
    write_colmap_text,
)
from .render import render_view
from .scene import PRESETS, build_scene, camera_poses

__all__ = ["PRESETS", "synthesize", "intrinsics"]


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) PINHOLE calibration of the synthetic camera (about 58 degrees horizontal FOV)."""
    f = 0.9 * width
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def _check_args(num_images, preset, size) -> None:
    if isinstance(num_images, bool) or not isinstance(num_images, (int, np.integer)):
        raise GroupmatchError(f"num_images must be an integer, got {num_images!r}.")
    if num_images < 1:
        raise GroupmatchError(f"num_images must be at least 1, got {num_images}.")
    if preset not in PRESETS:
        raise GroupmatchError(
            f"Unknown synthetic preset {preset!r}; choose one of {', '.join(PRESETS)}."
        )
    if len(size) != 2 or any(int(s) != s or s < 16 for s in size):
        raise GroupmatchError(f"size must be (width, height) with both >= 16 pixels, got {size}.")


MANIFEST = "synth.json"  # the files synthesize wrote into the folder: only these are its own
GT_FILES = (
    "gt/cameras.txt",
    "gt/images.txt",
    "gt/points3D.txt",
    "gt/overlap.npy",
    "gt/covisibility.npy",
)


def synthesize(
    out_dir: Path,
    num_images: int = 20,
    seed: int = 0,
    preset: str = "easy",
    textures: Path | None = None,
    size: tuple[int, int] = (640, 480),
    spacing: float | None = None,
) -> Path:
    """Render ``num_images`` views of a synthetic scene with ground truth into ``out_dir``.

    preset: ``easy`` (a few boxes in a room), ``occluded`` (many boxes and pillars),
    ``repetitive`` (identical objects sharing one texture). textures: a folder of photos to
    texture surfaces with; procedural textures if None. size: (width, height). spacing: degrees
    between neighbouring views (default 10, or 360 / num_images if smaller); views that do not
    fit on one ring go on further rings at other heights.
    """
    _check_args(num_images, preset, size)
    if spacing is not None and not 0 < spacing <= 120:
        raise GroupmatchError(f"spacing must be in (0, 120] degrees, got {spacing!r}.")
    width, height = int(size[0]), int(size[1])
    out_dir = Path(out_dir)
    scene_seq, camera_seq = np.random.SeedSequence(seed).spawn(2)
    scene = build_scene(np.random.default_rng(scene_seq), preset, width, textures)
    poses = camera_poses(np.random.default_rng(camera_seq), num_images, scene, spacing)

    digits = max(3, len(str(num_images - 1)))
    names = [f"{k:0{digits}d}.png" for k in range(num_images)]
    K = intrinsics(width, height)
    depth_names = [Path(n).stem + ".npy" for n in names]
    files = [*GT_FILES, *(f"images/{n}" for n in names), *(f"depth/{n}" for n in depth_names)]
    claim_folder(out_dir, files, MANIFEST, "synth", "the scene")
    write_colmap_text(out_dir / "gt", K, width, height, poses, names)
    # Render from the poses as read back from the text files, so images and gt agree exactly.
    gt = load_ground_truth(out_dir)

    image_dir, depth_dir = out_dir / "images", out_dir / "depth"
    image_dir.mkdir(parents=True, exist_ok=True)
    depth_dir.mkdir(parents=True, exist_ok=True)
    depths = []
    for name, depth_name in zip(names, depth_names, strict=True):
        g = gt[name]
        image, depth = render_view(scene, g["K"], g["R"], g["t"], width, height)
        if not cv2.imwrite(str(image_dir / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise GroupmatchError(f"Could not write {image_dir / name}.", exit_code=1)
        np.save(depth_dir / depth_name, depth)
        depths.append(depth)

    stride = max(1, round(width / 160))
    counts, seen, total = visibility_counts(
        depths,
        [gt[n]["K"] for n in names],
        [gt[n]["R"] for n in names],
        [gt[n]["t"] for n in names],
        stride=stride,
    )
    np.save(out_dir / "gt" / "overlap.npy", pixel_overlap(counts, total))
    np.save(out_dir / "gt" / "covisibility.npy", covisibility_from_counts(counts, seen))
    return out_dir
