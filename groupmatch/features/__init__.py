"""The features stage: local features of every image into ``features.h5`` (hloc's layout).

Keypoints are stored in original-image pixels in COLMAP's convention (the centre of the top-left
pixel is (0.5, 0.5)), whatever size the extractor ran at. Images already in the file are skipped,
and unreadable images are skipped with a warning.
"""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import GroupmatchError
from ..executor import LocalExecutor
from ..images import decode_image, find_duplicates, list_images, read_image_bytes, resize_max
from ..io import atomic_h5, list_feature_names, write_features
from ..text import plural

logger = logging.getLogger("groupmatch")

EXTRACTORS = ("disk", "sift")
CHUNK = 16  # images written per atomic commit of the h5 file: bounds what a kill loses


def make_extractor(conf: dict, device: str = "auto"):
    """The extractor named by ``conf["type"]``, configured by the rest of ``conf``."""
    kind = conf.get("type", "disk")
    conf = {k: v for k, v in conf.items() if v is not None}
    if kind == "sift":
        from .sift import SIFT

        return SIFT(conf)
    if kind == "disk":
        from .disk import DISK

        return DISK(conf, device=device)
    raise GroupmatchError(f"unknown feature type {kind!r}: use one of {', '.join(EXTRACTORS)}")


def extract_image(extractor, image: np.ndarray, resize: int | None) -> dict[str, np.ndarray]:
    """Run ``extractor`` on one image (resized) and map keypoints back to original pixels."""
    h, w = image.shape[:2]
    small, scale = resize_max(image, resize)
    feats = extractor(small)
    # COLMAP's convention puts pixel corners on integers, so rescaling is a plain product.
    feats["keypoints"] = feats["keypoints"] * np.float32(scale)
    if "scales" in feats:
        feats["scales"] = feats["scales"] * np.float32(scale)
    feats["image_size"] = np.array([w, h], np.int64)
    return feats


def _extract_file(extractor, item: tuple[str, bytes | str, int | None]):
    """One image's (path, bytes or read error, resize) -> ("ok", features) or ("skip", reason)."""
    path, data, resize = item
    if isinstance(data, str):
        return "skip", data
    try:
        image = decode_image(data, path, grayscale=extractor.grayscale)
    except GroupmatchError as exc:
        return "skip", str(exc)
    return "ok", extract_image(extractor, image, resize)


def _read_items(image_dir: Path, names: list[str], resize: int | None):
    for name in names:
        path = image_dir / name
        try:
            yield str(path), read_image_bytes(path), resize
        except GroupmatchError as exc:
            yield str(path), str(exc), resize


def extract(
    image_dir: Path,
    features_path: Path,
    conf: dict,
    names: list[str] | None = None,
    device: str = "auto",
    progress: bool = True,
    executor=None,
) -> tuple[Path, list[str], list[tuple[str, str]]]:
    """Extract features of ``names`` (default: every image below ``image_dir``), on
    ``executor`` (default: this process; see :mod:`groupmatch.executor`).

    Returns the features file, the names now in it (of those asked for) and the skipped
    (name, reason) pairs.
    """
    image_dir, features_path = Path(image_dir), Path(features_path)
    names = list_images(image_dir) if names is None else names
    duplicates = find_duplicates(image_dir, names)
    skipped: list[tuple[str, str]] = [
        (n, f"{image_dir / n} is identical to {first}: skipped") for n, first in duplicates.items()
    ]
    names = [n for n in names if n not in duplicates]
    done = set(list_feature_names(features_path))
    todo = [n for n in names if n not in done]
    if todo and len(todo) < len(names):
        logger.info(
            "features: %d of %d images already in %s, extracting %d",
            len(names) - len(todo),
            len(names),
            features_path.name,
            len(todo),
        )
    if todo:
        executor = executor or LocalExecutor()
        results = executor.map(
            _extract_file,
            _read_items(image_dir, todo, conf.get("resize_max")),
            setup=partial(make_extractor, conf, device),
        )
        bar = tqdm(total=len(todo), desc="features", unit="img", disable=not progress)
        try:  # the bar ends its line whatever stops the loop (an error comes on its own line)
            for start in range(0, len(todo), CHUNK):
                stopped = None
                with atomic_h5(features_path) as fd:
                    for name in todo[start : start + CHUNK]:
                        try:
                            status, value = next(results)
                        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM: keep the images done
                            stopped = exc
                            break
                        if status == "ok":
                            write_features(fd, name, value)
                        else:
                            skipped.append((name, value))
                        bar.update()
                if stopped is not None:
                    raise stopped
        finally:
            bar.close()
    if skipped:
        logger.warning(
            "skipped %s: %s",
            plural(len(skipped), "unreadable image"),
            "; ".join(r for _, r in skipped),
        )
    stored = set(list_feature_names(features_path))
    return features_path, [n for n in names if n in stored], sorted(skipped)
