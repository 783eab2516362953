"""Rebuild data_samples/fountain from ../shared/datasets/fountain-P11: images downscaled to
1024 px (JPEG quality 90) and the ground truth scaled to match.

    python benchmarks/make_data_samples.py
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import pycolmap

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT.parent / "shared" / "datasets" / "fountain-P11"
TARGET = ROOT / "data_samples" / "fountain"
MAX_SIDE = 1024


def main() -> None:
    if not SOURCE.is_dir():
        sys.exit(f"{SOURCE} not found")
    shutil.rmtree(TARGET, ignore_errors=True)
    (TARGET / "images").mkdir(parents=True)
    (TARGET / "gt").mkdir()
    rec = pycolmap.Reconstruction(str(SOURCE / "gt"))
    scale = None
    for path in sorted((SOURCE / "images").iterdir()):
        image = cv2.imread(str(path))
        h, w = image.shape[:2]
        scale = MAX_SIDE / max(h, w)
        small = cv2.resize(
            image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA
        )
        cv2.imwrite(str(TARGET / "images" / path.name), small, [cv2.IMWRITE_JPEG_QUALITY, 90])
    for camera in rec.cameras.values():
        camera.rescale(scale)
    rec.write_text(str(TARGET / "gt"))
    cam = next(iter(rec.cameras.values()))
    (TARGET / "camera.txt").write_text(",".join(f"{p:.3f}" for p in cam.params) + "\n")
    print(f"wrote {TARGET}: camera {cam.model.name} {cam.width}x{cam.height} {list(cam.params)}")


if __name__ == "__main__":
    main()
