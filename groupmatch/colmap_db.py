"""The verification stage: cameras, keypoints and matches into a COLMAP database, with seeded
two-view geometric verification (pycolmap).

Cameras: ``--camera-model`` with ``--camera-params`` sets one known camera shared by all images
(kept fixed by the mapper); otherwise each image gets COLMAP's guess from its EXIF focal length
(or 1.2 x the longest side without EXIF), and images of the same size, EXIF focal and EXIF camera
(make and model) share a camera, or with ``per_image`` (``--camera-mode per-image``) each image has
its own.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sqlite3
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .errors import GroupmatchError
from .io import read_features, read_matches_of_pairs

pycolmap.logging.minloglevel = 2

CAMERA_MODELS = tuple(m for m in pycolmap.CameraModelId.__members__ if m != "INVALID")


@dataclass(frozen=True)
class KnownCamera:
    model: str
    params: tuple[float, ...]


def parse_camera(model: str | None, params: str | None) -> KnownCamera | None:
    """Check ``--camera-model`` / ``--camera-params`` (COLMAP's parameter order for the model)."""
    if model is None and params is None:
        return None
    if model is None or params is None:
        raise GroupmatchError(
            "--camera-model and --camera-params go together: give both or neither"
        )
    model = model.upper()
    if model not in CAMERA_MODELS:
        raise GroupmatchError(
            f"unknown camera model {model!r}: use one of {', '.join(CAMERA_MODELS)}"
        )
    try:
        values = tuple(float(v) for v in params.replace(",", " ").split())
    except ValueError:
        raise GroupmatchError(
            f'--camera-params {params!r} is not a list of numbers: write e.g. "1380,768,512"'
        ) from None
    info = pycolmap.Camera(model=model, width=1, height=1).params_info
    expected = len(info.split(","))
    if len(values) != expected or not all(np.isfinite(values)):
        raise GroupmatchError(
            f"--camera-params for {model} takes {expected} finite numbers ({info}), "
            f"got {len(values)}: {params!r}"
        )
    return KnownCamera(model, values)


def check_camera(known: KnownCamera, width: int, height: int) -> None:
    """Refuse ``--camera-params`` that COLMAP's mapper would reject for images of ``width`` x
    ``height``: a focal length not positive or outside its ratio to the image size, a
    principal point outside the image, distortion beyond its limit."""
    cam = pycolmap.Camera(model=known.model, width=width, height=height, params=list(known.params))
    names = [n.strip() for n in cam.params_info.split(",")]
    limits = pycolmap.IncrementalMapperOptions()
    lo, hi = limits.min_focal_length_ratio, limits.max_focal_length_ratio
    size = f"{width}x{height}"
    for i in cam.focal_length_idxs():
        f = known.params[i]
        if f <= 0:
            raise GroupmatchError(
                f"--camera-params: focal length {names[i]} = {f:g} must be positive: give it in "
                f"pixels of the {size} images"
            )
        if not lo <= f / max(width, height) <= hi:
            raise GroupmatchError(
                f"--camera-params: focal length {names[i]} = {f:g} is {f / max(width, height):.3g}"
                f" x the longest side of the {size} images; COLMAP's mapper takes {lo:g} to "
                f"{hi:g} x: give it in pixels of these images"
            )
    pp = cam.principal_point_idxs()
    if pp:
        cx, cy = (known.params[i] for i in pp)
        if not (0 <= cx <= width and 0 <= cy <= height):
            raise GroupmatchError(
                f"--camera-params: principal point ({cx:g}, {cy:g}) lies outside the {size} "
                f"images: give {names[pp[0]]} in [0, {width}] and {names[pp[1]]} in [0, {height}]"
            )
    for i in cam.extra_params_idxs():
        if abs(known.params[i]) > limits.max_extra_param:
            raise GroupmatchError(
                f"--camera-params: {names[i]} = {known.params[i]:g} is beyond what COLMAP's "
                f"mapper accepts for {known.model} (|{names[i]}| <= {limits.max_extra_param:g}): "
                "check the value and its order"
            )
    if cam.has_bogus_params(lo, hi, limits.max_extra_param):
        raise GroupmatchError(
            f"--camera-params {known.params} are not accepted by COLMAP's mapper for {size} "
            f"images ({cam.params_info}): check the values and their order"
        )


def exif_camera_model(path: Path) -> str | None:
    """COLMAP's EXIF camera key of a photo ("make-model-focal-WxH"; None without an EXIF make,
    model and focal length)."""
    return _photo_exif(path)[2]


def _photo_exif(path: Path) -> tuple[float | None, tuple[int, int] | None, str | None]:
    """A photo's EXIF focal length in pixels (None without one), stored size and COLMAP camera
    key, from one read of the file: what ``pycolmap.infer_camera_from_image`` reads, kept per
    file version, since a run asks for every photo's camera more than once."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        return None, None, None
    return _read_photo_exif(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=65536)  # a few small values a photo: collections of any size
def _read_photo_exif(path: str, mtime_ns: int, size: int):
    try:
        bitmap = pycolmap.Bitmap.read(path, False)
    except Exception:  # a format pycolmap cannot read: the size alone decides
        bitmap = None
    if bitmap is None:
        return None, None, None
    return bitmap.exif_focal_length(), (bitmap.width, bitmap.height), bitmap.exif_camera_model()


def make_cameras(
    image_dir: Path,
    names: list[str],
    sizes: dict[str, tuple[int, int]],
    known: KnownCamera | None,
    per_image: bool = False,
) -> tuple[list[pycolmap.Camera], dict[str, int]]:
    """Cameras and, per image, the index of its camera in that list: images share one when they
    have the same size, focal guess and EXIF camera (make and model); ``per_image``: one camera
    per image, each from its own EXIF or size."""
    if known is not None:
        w, h = sizes[names[0]]
        others = [n for n in names if sizes[n] != (w, h)]
        if others:
            raise GroupmatchError(
                f"--camera-params sets one camera, but {others[0]} is {sizes[others[0]][0]}x"
                f"{sizes[others[0]][1]} and {names[0]} is {w}x{h}: drop the known camera"
            )
        cam = pycolmap.Camera(model=known.model, width=w, height=h, params=list(known.params))
        cam.has_prior_focal_length = True
        return [cam], {n: 0 for n in names}
    cameras: list[pycolmap.Camera] = []
    keys: dict[tuple, int] = {}
    index: dict[str, int] = {}
    for name in names:
        w, h = sizes[name]
        exif_focal, stored, exif_key = _photo_exif(image_dir / name)
        focal_prior = exif_focal is not None and exif_focal > 0
        # the EXIF focal is for the file's stored size; express it in the decoded size
        focal = exif_focal * max(w, h) / max(stored) if focal_prior else 1.2 * max(w, h)
        if per_image:
            key = name
        else:  # two camera bodies at one size and focal are still two cameras
            key = (w, h, round(focal, 3), focal_prior, exif_key)
        if key not in keys:
            cam = pycolmap.Camera(
                model="SIMPLE_RADIAL", width=w, height=h, params=[focal, w / 2, h / 2, 0.0]
            )
            cam.has_prior_focal_length = focal_prior
            keys[key] = len(cameras)
            cameras.append(cam)
        index[name] = keys[key]
    return cameras, index


def cameras_by_name(
    image_dir: Path,
    names: list[str],
    features_path: Path,
    known: KnownCamera | None,
    per_image: bool = False,
) -> dict[str, pycolmap.Camera]:
    """The camera of every image, as :func:`build_database` writes them."""
    sizes = {n: tuple(int(v) for v in read_features(features_path, n)["image_size"]) for n in names}
    cameras, index = make_cameras(image_dir, names, sizes, known, per_image)
    return {n: cameras[index[n]] for n in names}


def verify_pair(
    cam0: pycolmap.Camera,
    kpts0: np.ndarray,
    cam1: pycolmap.Camera,
    kpts1: np.ndarray,
    matches: np.ndarray,
    max_error: float = 4.0,
    seed: int = 0,
    min_inliers: int = 15,
) -> pycolmap.TwoViewGeometry:
    """Seeded two-view geometry of one pair (calibrated when both cameras have a focal prior)."""
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = seed
    opts.ransac.max_error = max_error
    opts.min_num_inliers = min_inliers
    opts.compute_relative_pose = True
    if len(matches) < 5:
        return pycolmap.TwoViewGeometry()
    return pycolmap.estimate_two_view_geometry(
        cam0,
        kpts0.astype(np.float64),
        cam1,
        kpts1.astype(np.float64),
        matches.astype(np.uint32),
        opts,
    )


def verified_pairs(database: Path, min_inliers: int = 1) -> dict[tuple[str, str], int]:
    """The pairs of a COLMAP database whose verified two-view geometry has ``min_inliers`` or
    more inliers: (name0, name1), the names sorted, -> inliers."""
    with pycolmap.Database.open(database) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    pairs = {}
    for pair_id, count in zip(pair_ids, counts, strict=True):
        if count >= min_inliers:
            a, b = sorted(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
            pairs[a, b] = int(count)
    return pairs


def database_ok(path: Path, names: list[str]) -> bool:
    """Whether ``path`` is a COLMAP database holding exactly the images ``names``; read-only
    (pycolmap's open would write to it)."""
    try:
        with contextlib.closing(
            sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode=ro", uri=True)
        ) as db:
            stored = sorted(row[0] for row in db.execute("SELECT name FROM images"))
    except sqlite3.Error:  # not a database, or not COLMAP's
        return False
    return stored == sorted(names)


def build_database(
    image_dir: Path,
    features_path: Path,
    matches_path: Path,
    names: list[str],
    pairs: list[tuple[str, str]],
    database_path: Path,
    known_camera: KnownCamera | None = None,
    seed: int = 0,
    max_error: float = 4.0,
    num_threads: int | None = None,
    per_image: bool = False,
) -> dict:
    """Write ``database_path`` from scratch (through a temporary file); returns statistics:
    ``pairs`` matched, ``verified`` pairs with a geometry, ``inliers`` in all. ``per_image``:
    one camera per image (:func:`make_cameras`)."""
    feats = {n: read_features(features_path, n) for n in names}
    sizes = {n: tuple(int(v) for v in feats[n]["image_size"]) for n in names}
    cameras, cam_index = make_cameras(image_dir, names, sizes, known_camera, per_image)

    matches = [m for m, _ in read_matches_of_pairs(matches_path, pairs)]

    def verify(pair, m):
        a, b = pair
        tvg = verify_pair(
            cameras[cam_index[a]],
            feats[a]["keypoints"],
            cameras[cam_index[b]],
            feats[b]["keypoints"],
            m,
            max_error,
            seed,
        )
        return m, tvg

    threads = num_threads or min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(threads) as pool:
        results = list(pool.map(verify, pairs, matches))

    tmp = database_path.with_name(database_path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    stats = {"pairs": len(pairs), "verified": 0, "inliers": 0}
    with pycolmap.Database.open(tmp) as db:
        cam_ids = [db.write_camera(cam) for cam in cameras]
        image_ids = {}
        for name in names:
            image_ids[name] = db.write_image(
                pycolmap.Image(name=name, camera_id=cam_ids[cam_index[name]])
            )
            db.write_keypoints(image_ids[name], feats[name]["keypoints"].astype(np.float32))
        for (a, b), (m, tvg) in zip(pairs, results, strict=True):
            db.write_matches(image_ids[a], image_ids[b], m.astype(np.uint32))
            db.write_two_view_geometry(image_ids[a], image_ids[b], tvg)
            if len(tvg.inlier_matches) > 0:
                stats["verified"] += 1
                stats["inliers"] += len(tvg.inlier_matches)
    os.replace(tmp, database_path)
    return stats
