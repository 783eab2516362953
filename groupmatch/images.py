"""Finding and reading the input images.

Image names are paths relative to the image folder, with ``/`` separators, sorted. Files that
cannot be read are skipped with a warning that lists them; the run goes on.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from .errors import GroupmatchError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mts", ".mpg", ".mpeg")
# photo formats OpenCV cannot decode: said, not skipped in silence
UNREADABLE_PHOTO_EXTENSIONS = (
    *(".heic", ".heif"),  # phones
    *(".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2"),  # camera RAW
)
MIN_SIDE = 64  # smaller images hold too few features to match

logger = logging.getLogger("groupmatch")


def list_images(image_dir: Path | str) -> list[str]:
    """Relative names of the files with an image extension below ``image_dir``, sorted.

    Links to folders are followed (once each); hidden files and folders are left out."""
    image_dir = Path(image_dir)
    if image_dir.is_file() and image_dir.suffix.lower() in VIDEO_EXTENSIONS:
        raise GroupmatchError(
            f"image folder {image_dir} is a video: extract its frames into a folder first "
            f"(groupmatch frames {image_dir} FRAMES), then reconstruct that folder with --pairs "
            "sequential"
        )
    if image_dir.is_file():
        raise GroupmatchError(
            f"image folder {image_dir} is a file: pass the folder that holds the photos"
        )
    if not image_dir.is_dir():
        raise GroupmatchError(f"image folder {image_dir} does not exist: pass a folder of photos")
    names, unreadable = [], []
    seen = set()  # real folders walked, so that a link to a folder above is not a loop
    for root, dirs, files in os.walk(image_dir, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        rel = Path(root).relative_to(image_dir)
        for f in files:
            if f.startswith(".") or not (Path(root) / f).is_file():
                continue
            suffix = Path(f).suffix.lower()
            if suffix in IMAGE_EXTENSIONS:
                names.append((rel / f).as_posix())
            elif suffix in UNREADABLE_PHOTO_EXTENSIONS:
                unreadable.append((rel / f).as_posix())
    names.sort()
    if unreadable:
        unreadable.sort()
        kinds = ", ".join(sorted({Path(n).suffix.lower() for n in unreadable}))
        what = (
            f"{len(unreadable)} photo(s) in a format OpenCV cannot read ({kinds}: HEIC or camera "
            f"RAW), e.g. {unreadable[0]}"
        )
        fix = "convert them to JPEG first (e.g. magick mogrify -format jpg *.heic)"
        if not names:
            raise GroupmatchError(f"no readable images in {image_dir}: it holds {what}: {fix}")
        logger.warning("left out %s: %s to include them", what, fix)
    if not names:
        raise GroupmatchError(
            f"no images found in {image_dir}: expected files ending in "
            + ", ".join(IMAGE_EXTENSIONS)
        )
    return names


def read_image_bytes(path: Path | str) -> bytes:
    """The bytes of an image file (GroupmatchError naming the file if it cannot be read)."""
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise GroupmatchError(f"cannot read {path}: {exc.strerror}") from None


def decode_image(data: bytes, path: Path | str, grayscale: bool = False) -> np.ndarray:
    """Decode an image file's bytes as uint8 RGB (H, W, 3) or grayscale (H, W), EXIF
    orientation applied; ``path`` names the file in errors.

    16-bit images are scaled to 8 bits, alpha is dropped, palettes are expanded. Raises
    GroupmatchError (naming the file) if it cannot be decoded or is too small.
    """
    buffer = np.frombuffer(data, dtype=np.uint8)
    flags = cv2.IMREAD_ANYDEPTH | (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    try:
        image = cv2.imdecode(buffer, flags) if buffer.size else None
    except cv2.error:  # e.g. a header claiming a size beyond OpenCV's limits
        image = None
    if image is None:
        raise GroupmatchError(f"cannot decode {path}: not an image or corrupt; remove or replace")
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if not grayscale:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if min(image.shape[:2]) < MIN_SIDE:
        raise GroupmatchError(
            f"{path} is {image.shape[1]}x{image.shape[0]} px, too small to match "
            f"(at least {MIN_SIDE} px a side): skipped; remove it or use a larger copy"
        )
    return image


def read_image(path: Path | str, grayscale: bool = False) -> np.ndarray:
    """Read an image file: :func:`decode_image` of its bytes."""
    return decode_image(read_image_bytes(path), path, grayscale)


def first_image_size(image_dir: Path | str, names: list[str]) -> tuple[int, int]:
    """(width, height) of the first image of ``names`` that can be read, as it is decoded."""
    for name in names:
        try:
            image = read_image(Path(image_dir) / name, grayscale=True)
        except GroupmatchError:
            continue
        return image.shape[1], image.shape[0]
    if len(names) == 1:
        raise GroupmatchError(f"the image in {image_dir} cannot be read")
    raise GroupmatchError(f"none of the {len(names)} images in {image_dir} can be read")


def find_duplicates(image_dir: Path | str, names: list[str]) -> dict[str, str]:
    """Files whose bytes equal an earlier file's: {duplicate name: first name}."""
    image_dir = Path(image_dir)
    first: dict[str, str] = {}
    duplicates: dict[str, str] = {}
    for name in names:
        try:
            digest = hashlib.sha1((image_dir / name).read_bytes()).hexdigest()
        except OSError:
            continue  # reported when the image is read
        if digest in first:
            duplicates[name] = first[digest]
        else:
            first[digest] = name
    return duplicates


def resize_max(image: np.ndarray, max_side: int | None) -> tuple[np.ndarray, float]:
    """Downscale so the longest side is at most ``max_side``; returns the image and the scale
    factor from the resized to the original pixel grid (>= 1)."""
    h, w = image.shape[:2]
    if not max_side or max(h, w) <= max_side:
        return image, 1.0
    scale = max(h, w) / max_side
    size = (max(1, round(w / scale)), max(1, round(h / scale)))
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return resized, max(h, w) / max(size)
