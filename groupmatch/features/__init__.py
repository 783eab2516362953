"""The features stage: local features of every image into ``features.h5`` (hloc's layout).

Keypoints are stored in original-image pixels in COLMAP's convention (the centre of the top-left
pixel is (0.5, 0.5)), whatever size the extractor ran at. Images already in the file are skipped,
and unreadable, too small or duplicate images are skipped with a warning.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
from functools import partial
from pathlib import Path

import h5py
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


def image_stamp(path: Path, data: bytes | None = None) -> dict:
    """What ``features.h5`` records of the file an image's features come from (attributes of
    its group): size, mtime and the SHA-1 of its bytes."""
    st = path.stat()
    digest = hashlib.sha1(path.read_bytes() if data is None else data).hexdigest()
    return {"source_size": st.st_size, "source_mtime_ns": st.st_mtime_ns, "source_sha1": digest}


def sync_features(image_dir: Path, features_path: Path, names: list[str]) -> dict[str, list[str]]:
    """Bring ``features.h5`` in line with the photo folder before a run: the features of images
    no longer in ``image_dir`` (``removed``) and of those whose file changed since (``replaced``:
    another size or mtime, and other bytes) are deleted; ``added`` are the ``names`` it lacks.
    A file touched but unchanged only gets its new mtime recorded, and features from before the
    records existed get them."""
    image_dir, features_path = Path(image_dir), Path(features_path)
    changes: dict[str, list[str]] = {"removed": [], "replaced": [], "added": []}
    stored = list_feature_names(features_path) if features_path.is_file() else []
    with h5py.File(features_path, "r") if stored else contextlib.nullcontext() as fd:
        recorded = {n: dict(fd[n].attrs) for n in stored}
    restamp = {}
    for name in stored:
        path, old = image_dir / name, recorded[name]
        if not path.is_file():
            changes["removed"].append(name)
            continue
        st = path.stat()
        if (st.st_size, st.st_mtime_ns) == (old.get("source_size"), old.get("source_mtime_ns")):
            continue
        stamp = image_stamp(path)
        if "source_sha1" in old and stamp["source_sha1"] != old["source_sha1"]:
            changes["replaced"].append(name)
        else:
            restamp[name] = stamp
    have = set(stored)
    changes["added"] = [n for n in names if n not in have]
    if changes["removed"] or changes["replaced"] or restamp:
        with atomic_h5(features_path) as fd:
            for name in changes["removed"] + changes["replaced"]:
                del fd[name]
            for name, stamp in restamp.items():
                fd[name].attrs.update(stamp)
    return changes


def describe_changes(changes: dict[str, list[str]]) -> str:
    """``1 image removed, 2 replaced, 1 added``: the counts of :func:`sync_features`."""
    parts = [(len(changes.get(k, [])), k) for k in ("removed", "replaced", "added")]
    parts = [(n, k) for n, k in parts if n]
    if not parts:
        return ""
    (n0, k0), rest = parts[0], parts[1:]
    return ", ".join([f"{plural(n0, 'image')} {k0}"] + [f"{n} {k}" for n, k in rest])


def _read_items(image_dir: Path, names: list[str], resize: int | None, stamps: dict):
    for name in names:
        path = image_dir / name
        try:
            data = read_image_bytes(path)
            stamps[name] = image_stamp(path, data)
            yield str(path), data, resize
        except (GroupmatchError, OSError) as exc:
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
    sync_features(image_dir, features_path, names)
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
        stamps: dict[str, dict] = {}
        results = executor.map(
            _extract_file,
            _read_items(image_dir, todo, conf.get("resize_max"), stamps),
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
                            fd[name].attrs.update(stamps[name])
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
            plural(len(skipped), "image"),  # unreadable, too small, or a duplicate
            "; ".join(r for _, r in skipped),
        )
    stored = set(list_feature_names(features_path))
    return features_path, [n for n in names if n in stored], sorted(skipped)
