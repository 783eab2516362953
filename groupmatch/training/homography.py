"""Homography groups from real photos: the first training stage of the CoMatcher paper.

Each photo gives ``views`` images (a random homography each: crop scale, rotation, perspective,
then photometric changes, noise and blur), written as PNGs with their DISK features and a label
cache ``groups.pt`` in :mod:`.records`' layout (``kind`` "homography"), plus ``H`` (V, 3, 3)
float64, each view's homography from photo pixels to view pixels. Every view is a target once,
with 2-4 sources drawn among the other views that share ``min_matches`` true matches with it (a view
without two such sources is no target); labels and the sources' tracks come from the composed warps
(:func:`groupmatch.synthetic.geometry.labels_from_projections`), so they are exact.

Pixels: COLMAP's convention (pixel corners on integers) for keypoints; the homographies act on
it too (OpenCV's warp puts pixel centres on integers, :func:`warp_view` shifts by half a pixel).
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import GroupmatchError
from ..features import extract
from ..io import read_features
from ..synthetic.geometry import labels_from_projections
from .config import default_homography
from .records import CACHE, feature_record, label_group, save_atomic
from .synthetic import texture_splits

_SHIFT = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]], np.float64)  # OpenCV -> COLMAP pixels


def random_homography(
    rng: np.random.Generator, photo_size: tuple[int, int], conf: dict
) -> np.ndarray:
    """(3, 3) homography from photo pixels to view pixels: a random crop of the photo (scale,
    rotation about its centre, jittered corners) mapped onto the view's frame."""
    pw, ph = photo_size
    vw, vh = conf["size"]
    side = rng.uniform(*conf["scale"])
    # the crop keeps the view's aspect and fits the photo at side 1
    fit = min(pw / vw, ph / vh)
    cw, ch = vw * fit * side, vh * fit * side
    cx = rng.uniform(cw / 2, pw - cw / 2) if pw > cw else pw / 2
    cy = rng.uniform(ch / 2, ph - ch / 2) if ph > ch else ph / 2
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [cw / 2, ch / 2]
    corners += rng.uniform(-1, 1, (4, 2)) * conf["perspective"] * np.array([cw, ch]) / 2
    a = np.deg2rad(rng.uniform(-conf["rotation"], conf["rotation"]))
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    quad = corners @ rot.T + [cx, cy]
    frame = np.array([[0, 0], [vw, 0], [vw, vh], [0, vh]], np.float64)
    return cv2.getPerspectiveTransform(quad.astype(np.float32), frame.astype(np.float32)).astype(
        np.float64
    )


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) mapped by H (3, 3)."""
    p = np.concatenate([points, np.ones((len(points), 1))], 1) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:]


def photometric(image: np.ndarray, rng: np.random.Generator, conf: dict) -> np.ndarray:
    """Brightness, contrast, gamma, blur and noise of a uint8 image, drawn from ``rng``."""
    x = image.astype(np.float32) / 255
    x = (x - 0.5) * rng.uniform(*conf["contrast"]) + 0.5 + rng.uniform(-1, 1) * conf["brightness"]
    x = np.clip(x, 0, 1) ** rng.uniform(*conf["gamma"])
    sigma = rng.uniform(0, conf["blur"])
    if sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    x = x * 255 + rng.normal(0, rng.uniform(0, conf["noise"]), x.shape)
    return np.clip(x, 0, 255).round().astype(np.uint8)


def warp_view(photo: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The view of ``photo`` through H (COLMAP pixels), black outside the photo."""
    H_cv = np.linalg.inv(_SHIFT) @ H @ _SHIFT
    return cv2.warpPerspective(photo, H_cv, tuple(size), flags=cv2.INTER_LINEAR)


def project_between(
    kpts: np.ndarray, H_from: np.ndarray, H_to: np.ndarray, photo_size, view_size
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of one view in another (N, 2), and whether they show the photo there (N,)."""
    on_photo = apply_homography(np.linalg.inv(H_from), kpts)
    proj = apply_homography(H_to, on_photo)
    pw, ph = photo_size
    vw, vh = view_size
    inside = (on_photo >= 0).all(1) & (on_photo[:, 0] < pw) & (on_photo[:, 1] < ph)
    visible = inside & (proj >= 0).all(1) & (proj[:, 0] < vw) & (proj[:, 1] < vh)
    return proj, visible


def homography_labels(feats, Hs, photo_size, view_size, i, j, match_px=3.0, unmatched_px=5.0):
    """Exact labels of views i and j, as :func:`~groupmatch.synthetic.geometry.true_matches`."""
    ki, kj = feats[i]["keypoints"], feats[j]["keypoints"]
    p_ij, vis_ij = project_between(ki, Hs[i], Hs[j], photo_size, view_size)
    p_ji, vis_ji = project_between(kj, Hs[j], Hs[i], photo_size, view_size)
    return labels_from_projections(ki, kj, p_ij, vis_ij, p_ji, vis_ji, match_px, unmatched_px)


def build_photo_scene(
    scene_dir: Path, photo: Path, seed: int, conf: dict, hconf: dict, features: dict
) -> Path:
    """Views, features and label cache of one photo (each step skipped when done)."""
    scene_dir = Path(scene_dir)
    cache = scene_dir / CACHE
    if cache.is_file():
        return cache
    rng = np.random.default_rng(seed)
    image = cv2.cvtColor(cv2.imread(str(photo), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    photo_size = (image.shape[1], image.shape[0])
    view_size = tuple(hconf["size"])
    n_views = int(hconf["views"])
    Hs = [random_homography(rng, photo_size, hconf) for _ in range(n_views)]
    names = [f"{k:03d}.png" for k in range(n_views)]
    (scene_dir / "images").mkdir(parents=True, exist_ok=True)
    for name, H in zip(names, Hs, strict=True):
        view = photometric(warp_view(image, H, view_size), rng, hconf)
        cv2.imwrite(str(scene_dir / "images" / name), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
    extract(scene_dir / "images", scene_dir / "features.h5", dict(features), names, progress=False)
    feats = [read_features(scene_dir / "features.h5", n) for n in names]

    @functools.cache
    def labels(i, j):
        return homography_labels(feats, Hs, photo_size, view_size, i, j)

    lo, hi = conf["num_sources"]
    groups = []
    for t in range(n_views):
        # sources share at least min_matches true matches with the target (views of disjoint
        # crops teach nothing)
        others = [s for s in range(n_views) if s != t]
        others = [s for s in others if len(labels(s, t)[0]) >= hconf["min_matches"]]
        m = min(int(rng.integers(lo, hi + 1)), len(others))
        if m < 2:
            continue
        sources = sorted(int(s) for s in rng.choice(others, m, replace=False))
        groups.append(label_group(feats, t, sources, labels))
    data = {
        "kind": "homography",
        "photo": photo.name,
        "names": names,
        "H": torch.from_numpy(np.stack(Hs)),
        "features": [feature_record(f) for f in feats],
        "groups": groups,
    }
    return save_atomic(data, cache)


def homography_error(
    x0: np.ndarray, x1: np.ndarray, H0: np.ndarray, H1: np.ndarray, size, seed: int = 0
) -> float:
    """Mean corner error (pixels) of the homography estimated from matches x0 -> x1 (view 0 to
    view 1, OpenCV RANSAC 3 px) against the true H1 H0^-1; inf with fewer than 4 matches."""
    if len(x0) < 4:
        return float("inf")
    cv2.setRNGSeed(seed)
    H, _ = cv2.findHomography(x0.astype(np.float64), x1.astype(np.float64), cv2.RANSAC, 3.0)
    if H is None:
        return float("inf")
    w, h = size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    true = apply_homography(H1 @ np.linalg.inv(H0), corners)
    err = np.linalg.norm(apply_homography(H, corners) - true, axis=1).mean()
    return float(err) if np.isfinite(err) else float("inf")


def split_photos(conf: dict, split: str) -> list[Path]:
    """The photos of a split (:func:`texture_splits`, sorted): bsds500 [0, val_texture_split)
    train, the rest and misc validation."""
    folder = texture_splits(Path(conf["textures"]), Path(conf["root"]), conf["val_texture_split"])
    return sorted(folder[split].iterdir())


def build_split(conf: dict, split: str, progress: bool = True) -> list[Path]:
    """Build (or reuse) the homography scenes of ``split``: one per photo, the first
    ``homography.{split}_photos`` of the split's photos (null: all). Returns the cache paths."""
    hconf = {**default_homography, **(conf.get("homography") or {})}
    if not conf["textures"]:
        raise GroupmatchError("Homography groups need photos: set data.textures.")
    photos = split_photos(conf, split)
    count = hconf[f"{split}_photos"]
    photos = photos if count is None else photos[: int(count)]
    features = dict(hconf["features"] or conf["features"])
    root = Path(conf["root"]) / f"homography_{split}"
    seed0 = int(hconf["seed"]) + (0 if split == "train" else 100000)
    out = []
    for k, photo in enumerate(photos):
        out.append(build_photo_scene(root / f"{k:04d}", photo, seed0 + k, conf, hconf, features))
        if progress and ((k + 1) % 20 == 0 or k + 1 == len(photos)):
            print(f"[homography {split}] {k + 1}/{len(photos)} done", flush=True)
    return out


__all__ = [
    "apply_homography",
    "build_photo_scene",
    "build_split",
    "homography_error",
    "homography_labels",
    "photometric",
    "project_between",
    "random_homography",
    "split_photos",
    "warp_view",
]
