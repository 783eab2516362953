"""Reference geometry of a real photo set: sparse 3D points that supervise and evaluate matching.

A scene with ground-truth cameras (a COLMAP model in ``gt/``) gets its points from the photos'
own features: SIFT and DISK matches of nearby views (:func:`view_pairs`), mutual nearest
neighbours kept only within ``epipolar_px`` of the ground-truth epipolar lines, merged into
tracks (``tracks.build_tracks``) and triangulated with the cameras held fixed
(:func:`triangulate_tracks`: DLT, the worst observation dropped while a track reprojects worse
than ``max_reprojection`` px, at least ``min_views`` views and a triangulation angle of
``min_angle`` degrees). A scene without ground truth gets a COLMAP SIFT reconstruction
(:func:`colmap_reference`), pseudo ground truth as MegaDepth's models are; where its points are
few, points of other features are added the same way, with its cameras held fixed
(:func:`add_triangulated`).

Both are written as ``reference.h5``::

    attrs        source ("gt" | "colmap"), names (JSON list), cameras (JSON: per image model,
                 width, height, params), stats (JSON)
    R (N, 3, 3), t (N, 3)   cam_from_world of every image (zeros where not registered)
    registered (N,) bool
    points3D (P, 3) float64, error (P,) mean reprojection error (px), angle (P,) degrees
    obs_image (O,) int32, obs_point (O,) int32, obs_xy (O, 2) float32 (COLMAP pixels)

Everything per scene is cached under its output folder and skipped when done.
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from .errors import GroupmatchError
from .io import atomic_h5, list_feature_names, read_features
from .retrieval import mutual_nn
from .tracks import build_tracks

logger = logging.getLogger("groupmatch")

REFERENCE = "reference.h5"

default_reference = {
    "features": ["sift", "disk"],  # feature files <kind>.h5 in the scene's output folder
    "pairs_per_image": 10,  # nearest views by optical-axis angle
    "max_pair_angle": 60.0,  # degrees between optical axes
    "ratio": {"sift": 0.9, "disk": 1.0},  # mutual NN ratio test per feature kind
    # stricter than 2 px and 1.5 px: on a synthetic scene with depth (seed 11) 2.5% of the
    # labels these points give disagree with the depth maps' at those, 1.6% at these
    # (docs/models.md)
    "epipolar_px": 1.0,  # symmetric epipolar distance to the ground truth
    "max_reprojection": 1.0,  # px, every observation of a kept point
    "min_views": 3,
    "min_angle": 2.0,  # degrees, largest angle between two rays of a point
}


# --- cameras -----------------------------------------------------------------------------


def camera_dict(camera: pycolmap.Camera) -> dict:
    """A camera as plain JSON values."""
    return {
        "model": camera.model.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(p) for p in camera.params],
    }


def camera_from_dict(d: dict) -> pycolmap.Camera:
    return pycolmap.Camera(
        model=d["model"], width=d["width"], height=d["height"], params=np.asarray(d["params"])
    )


def load_gt(gt_dir: Path, names: list[str]) -> tuple[list[pycolmap.Camera], np.ndarray, np.ndarray]:
    """Cameras, R (N, 3, 3) and t (N, 3) cam_from_world of ``names`` in a COLMAP model."""
    try:
        rec = pycolmap.Reconstruction(str(gt_dir))
    except Exception:
        raise GroupmatchError(f"{gt_dir} is not a COLMAP model: expected cameras, images") from None
    by_name = {im.name: im for im in rec.images.values()}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise GroupmatchError(
            f"{gt_dir}: no ground-truth pose for {len(missing)} images ({', '.join(missing[:3])})"
        )
    cams, R, t = [], [], []
    for n in names:
        im = by_name[n]
        pose = im.cam_from_world()
        cams.append(rec.cameras[im.camera_id])
        R.append(pose.rotation.matrix())
        t.append(pose.translation)
    return cams, np.stack(R), np.stack(t)


def normalized(camera: pycolmap.Camera, xy: np.ndarray) -> np.ndarray:
    """Undistorted normalized image coordinates (N, 2) of COLMAP pixels (N, 2)."""
    if len(xy) == 0:
        return np.zeros((0, 2))
    return camera.cam_from_img(np.asarray(xy, np.float64))


def project(
    camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of world points X (N, 3) and their depths (N,); NaN pixels behind."""
    Xc = X @ R.T + t
    z = Xc[:, 2]
    uv = np.full((len(X), 2), np.nan)
    front = z > 1e-9
    if front.any():
        uv[front] = camera.img_from_cam(Xc[front])
    return uv, z


def centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centres (N, 3) of cam_from_world poses."""
    return -np.einsum("nji,nj->ni", R, t)


# --- pairs and matches ----------------------------------------------------------------------


def view_pairs(R: np.ndarray, k: int, max_angle: float) -> list[tuple[int, int]]:
    """Pairs (i < j): each image with its ``k`` views of smallest optical-axis angle below
    ``max_angle`` degrees."""
    axes = R[:, 2, :]
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))
    np.fill_diagonal(angle, np.inf)
    pairs = set()
    for i in range(len(R)):
        for j in np.argsort(angle[i], kind="stable")[:k]:
            if angle[i, j] < max_angle:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def wide_baseline_subset(
    R: np.ndarray,
    min_angle: float = 20.0,
    max_angle: float = 40.0,
    max_views: int = 16,
    min_views: int = 8,
) -> list[int]:
    """Indices of a subset of views whose neighbours are ``min_angle``-``max_angle`` degrees
    apart (optical axes): from view 0, the view nearest the chosen ones among those at least
    ``min_angle`` from all of them, while it is within ``max_angle`` and fewer than
    ``max_views`` are chosen. A capture that ``min_views`` views at that spacing cannot span
    is subsampled at 2 degrees less, down to half of ``min_angle``."""
    axes = R[:, 2, :]
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1, 1)))
    spacing = min_angle
    while True:
        chosen = [0]
        while len(chosen) < max_views:
            nearest = angle[:, chosen].min(1)
            nearest[chosen] = -1
            allowed = np.flatnonzero(nearest >= spacing)
            if len(allowed) == 0:
                break
            best = int(allowed[np.argmin(nearest[allowed])])
            if nearest[best] > max_angle:
                break
            chosen.append(best)
        if len(chosen) >= min_views or spacing - 2 < min_angle / 2:
            return sorted(chosen)
        spacing -= 2


def relative_pose(R0, t0, R1, t1) -> tuple[np.ndarray, np.ndarray]:
    """cam1_from_cam0 (R, t)."""
    R = R1 @ R0.T
    return R, t1 - R @ t0


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def epipolar_distance(
    x0: np.ndarray, x1: np.ndarray, R: np.ndarray, t: np.ndarray, f0: float, f1: float
) -> np.ndarray:
    """Symmetric epipolar distance (K,), approximately in pixels: the mean of the two
    point-to-line distances of normalized points x0, x1 (K, 2) under cam1_from_cam0 (R, t),
    each scaled by its image's focal length."""
    E = _skew(t / max(np.linalg.norm(t), 1e-12)) @ R
    h0, h1 = np.c_[x0, np.ones(len(x0))], np.c_[x1, np.ones(len(x1))]
    l1, l0 = h0 @ E.T, h1 @ E  # lines in image 1, in image 0
    num = np.abs((h1 * l1).sum(1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return 0.5 * (d0 * f0 + d1 * f1)


def epipolar_matches(
    desc0: np.ndarray,
    desc1: np.ndarray,
    x0: np.ndarray,
    x1: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    f0: float,
    f1: float,
    max_px: float,
    ratio: float = 1.0,
) -> np.ndarray:
    """Mutual nearest neighbours (K, 2) of unit descriptors kept within ``max_px`` of the
    epipolar geometry (normalized points x0, x1; cam1_from_cam0 R, t)."""
    m = mutual_nn(desc0, desc1, ratio)
    if len(m) == 0:
        return m
    d = epipolar_distance(x0[m[:, 0]], x1[m[:, 1]], R, t, f0, f1)
    return m[d < max_px]


# --- triangulation --------------------------------------------------------------------------


def dlt(xn: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Points (T, 3) from T tracks of L observations each: normalized coordinates xn
    (T, L, 2) and projection matrices P (T, L, 3, 4) (cam_from_world)."""
    rows0 = xn[..., 0, None] * P[..., 2, :] - P[..., 0, :]
    rows1 = xn[..., 1, None] * P[..., 2, :] - P[..., 1, :]
    A = np.concatenate([rows0, rows1], axis=1)  # (T, 2L, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:]


def triangulation_angles(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Largest angle (T,) in degrees between the rays from camera centres C (T, L, 3) to X."""
    rays = X[:, None] - C
    rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
    cos = np.einsum("tad,tbd->tab", rays, rays)
    return np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1, 1)))


def triangulate_tracks(
    tracks: list[np.ndarray],
    obs_image: np.ndarray,
    obs_xy: np.ndarray,
    cameras: list[pycolmap.Camera],
    R: np.ndarray,
    t: np.ndarray,
    max_reprojection: float = 1.5,
    min_views: int = 3,
    min_angle: float = 2.0,
    rounds: int = 10,
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray, np.ndarray]:
    """Triangulate tracks with the cameras fixed.

    tracks: per track the indices (L,) of its observations into obs_image (O,) and obs_xy
    (O, 2) COLMAP pixels. Each round triangulates every track (DLT on undistorted
    coordinates) and drops the worst observation of those that reproject worse than
    ``max_reprojection`` px or lie behind a camera; a track ends when all its observations
    pass or fewer than ``min_views`` remain. Kept: the tracks that pass, with their largest
    ray angle above ``min_angle`` degrees. Returns points (P, 3), their observation indices,
    mean reprojection errors (P,) and angles (P,).
    """
    obs_image = np.asarray(obs_image, np.int64)
    xn = np.zeros((len(obs_image), 2))
    for i in np.unique(obs_image):
        sel = obs_image == i
        xn[sel] = normalized(cameras[i], obs_xy[sel])
    P = np.concatenate([R, t[:, :, None]], axis=2)
    C = centres(R, t)
    pending = [np.asarray(tr, np.int64) for tr in tracks if len(tr) >= min_views]
    kept_X, kept_obs, kept_err, kept_ang = [], [], [], []
    for _ in range(rounds):
        if not pending:
            break
        by_len = defaultdict(list)
        for tr in pending:
            by_len[len(tr)].append(tr)
        pending = []
        for L, group in by_len.items():
            idx = np.stack(group)  # (T, L)
            img = obs_image[idx]
            X = dlt(xn[idx], P[img])
            err = np.full(idx.shape, np.inf)
            for i in np.unique(img):
                sel = img == i
                uv, z = project(cameras[i], R[i], t[i], X[np.nonzero(sel)[0]])
                e = np.linalg.norm(uv - obs_xy[idx[sel]], axis=1)
                err[sel] = np.where((z > 0) & np.isfinite(e), e, np.inf)
            worst = err.max(1)
            good = worst <= max_reprojection
            if good.any():
                ang = triangulation_angles(X[good], C[img[good]])
                ok = ang >= min_angle
                kept_X.append(X[good][ok])
                kept_obs.extend(idx[good][ok])
                kept_err.append(err[good][ok].mean(1))
                kept_ang.append(ang[ok])
            if L > min_views:
                for row, e in zip(idx[~good], err[~good], strict=True):
                    pending.append(np.delete(row, int(np.argmax(e))))
    if not kept_X:
        return np.zeros((0, 3)), [], np.zeros(0), np.zeros(0)
    return (
        np.concatenate(kept_X),
        kept_obs,
        np.concatenate(kept_err),
        np.concatenate(kept_ang),
    )


# --- the reference of a scene -------------------------------------------------------------


def scene_names(features_path: Path) -> list[str]:
    """The images of a scene's feature file, sorted."""
    return sorted(list_feature_names(features_path))


def _kind_observations(
    kind: str,
    out_dir: Path,
    names: list[str],
    cameras: list[pycolmap.Camera],
    R: np.ndarray,
    t: np.ndarray,
    pairs: list[tuple[int, int]],
    conf: dict,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, dict]:
    """Tracks of one feature kind over the whole scene: (tracks as observation indices,
    obs_image, obs_xy, counts)."""
    feats = [read_features(out_dir / f"{kind}.h5", n) for n in names]
    xn = [normalized(c, f["keypoints"]) for c, f in zip(cameras, feats, strict=True)]
    desc = []
    for f in feats:
        d = np.asarray(f["descriptors"], np.float32)
        desc.append(d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))
    focal = [float(c.mean_focal_length()) for c in cameras]
    ratio = float(conf["ratio"].get(kind, 1.0)) if isinstance(conf["ratio"], dict) else 1.0
    matches, total = {}, 0
    for i, j in pairs:
        Rij, tij = relative_pose(R[i], t[i], R[j], t[j])
        m = epipolar_matches(
            desc[i], desc[j], xn[i], xn[j], Rij, tij, focal[i], focal[j],
            conf["epipolar_px"], ratio,
        )  # fmt: skip
        matches[(i, j)] = m
        total += len(m)
    ids = build_tracks([len(f["keypoints"]) for f in feats], matches)
    obs_image = np.concatenate([np.full((x >= 0).sum(), k) for k, x in enumerate(ids)])
    obs_track = np.concatenate([x[x >= 0] for x in ids])
    obs_xy = np.concatenate([f["keypoints"][x >= 0] for f, x in zip(feats, ids, strict=True)])
    order = np.argsort(obs_track, kind="stable")
    splits = np.flatnonzero(np.diff(obs_track[order])) + 1
    tracks = np.split(order, splits) if len(order) else []
    counts = {"pairs": len(pairs), "matches": total, "tracks": len(tracks)}
    return tracks, obs_image, obs_xy.astype(np.float64), counts


def gt_reference(scene_dir: Path, out_dir: Path, conf: dict | None = None) -> Path:
    """``out_dir/reference.h5`` of a scene with ``gt/`` from the feature files in ``out_dir``
    (see the module docstring); skipped when it exists."""
    conf = {**default_reference, **(conf or {})}
    out_dir = Path(out_dir)
    path = out_dir / REFERENCE
    if path.is_file():
        return path
    t0 = time.time()
    kinds = list(conf["features"])
    for kind in kinds:
        if not (out_dir / f"{kind}.h5").is_file():
            raise GroupmatchError(f"{out_dir / (kind + '.h5')} is missing: extract {kind} first")
    names = scene_names(out_dir / f"{kinds[0]}.h5")
    for kind in kinds[1:]:
        names = [n for n in names if n in set(scene_names(out_dir / f"{kind}.h5"))]
    cameras, R, t = load_gt(Path(scene_dir) / "gt", names)
    X, err, ang, obs_img, obs_pt, obs_xy, stats = triangulated_points(
        out_dir, names, cameras, R, t, kinds, conf
    )
    stats["seconds"] = time.time() - t0
    write_reference(
        path, "gt", names, cameras, R, t, np.ones(len(names), bool), X, err, ang,
        obs_img, obs_pt, obs_xy, stats,
    )  # fmt: skip
    return path


def triangulated_points(
    out_dir: Path,
    names: list[str],
    cameras: list[pycolmap.Camera],
    R: np.ndarray,
    t: np.ndarray,
    kinds: list[str],
    conf: dict,
) -> tuple[np.ndarray, ...]:
    """Points of the feature files ``out_dir/<kind>.h5`` triangulated with the cameras (one per
    name) held fixed: (X (P, 3), error (P,), angle (P,), obs_image, obs_point, obs_xy, stats per
    kind); observations index ``names``."""
    pairs = view_pairs(R, conf["pairs_per_image"], conf["max_pair_angle"])
    X_all, obs_img, obs_pt, obs_xy, errs, angs, stats = [], [], [], [], [], [], {}
    offset = 0
    for kind in kinds:
        tracks, img, xy, counts = _kind_observations(
            kind, out_dir, names, cameras, R, t, pairs, conf
        )
        X, kept, err, ang = triangulate_tracks(
            tracks, img, xy, cameras, R, t,
            conf["max_reprojection"], conf["min_views"], conf["min_angle"],
        )  # fmt: skip
        for p, obs in enumerate(kept):
            obs_img.append(img[obs])
            obs_pt.append(np.full(len(obs), offset + p))
            obs_xy.append(xy[obs])
        X_all.append(X)
        errs.append(err)
        angs.append(ang)
        offset += len(X)
        lengths = [len(o) for o in kept]
        stats[kind] = {
            **counts,
            "points": len(X),
            "mean_track_length": float(np.mean(lengths)) if lengths else 0.0,
            "mean_reprojection": float(err.mean()) if len(err) else 0.0,
            "median_angle": float(np.median(ang)) if len(ang) else 0.0,
        }
    return (
        np.concatenate(X_all or [np.zeros((0, 3))]).reshape(-1, 3),
        np.concatenate(errs or [np.zeros(0)]),
        np.concatenate(angs or [np.zeros(0)]),
        np.concatenate(obs_img or [np.zeros(0, np.int64)]),
        np.concatenate(obs_pt or [np.zeros(0, np.int64)]),
        np.concatenate(obs_xy or [np.zeros((0, 2))]),
        stats,
    )


def add_triangulated(path: Path, out_dir: Path, kinds: list[str], conf: dict | None = None):
    """Add to a COLMAP reference (``path``) the points of the feature files ``out_dir/<kind>.h5``
    triangulated with its registered cameras held fixed, as a scene with ``gt/`` gets them.
    COLMAP's SIFT points alone put few of another extractor's keypoints on a point (6 matches a
    pair on 135 internet photos). Returns the kinds added (none when all were there already);
    their numbers are in ``stats["triangulated"]``."""
    conf = {**default_reference, **(conf or {})}
    ref = read_reference(path)
    stats = ref["stats"]
    done = dict(stats.get("triangulated") or {})
    todo = [k for k in kinds if k not in done]
    if not todo:
        return []
    t0 = time.time()
    reg = np.flatnonzero(ref["registered"])
    X, err, ang, img, pt, xy, added = triangulated_points(
        out_dir, [ref["names"][i] for i in reg], [ref["cameras"][i] for i in reg],
        ref["R"][reg], ref["t"][reg], todo, conf,
    )  # fmt: skip
    n = len(ref["points3D"])
    stats["triangulated"] = {**done, **added, "seconds": time.time() - t0}
    write_reference(
        path, ref["source"], ref["names"], ref["cameras"], ref["R"], ref["t"], ref["registered"],
        np.concatenate([ref["points3D"], X]), np.concatenate([ref["error"], err]),
        np.concatenate([ref["angle"], ang]), np.concatenate([ref["obs_image"], reg[img]]),
        np.concatenate([ref["obs_point"], n + pt]), np.concatenate([ref["obs_xy"], xy]), stats,
    )  # fmt: skip
    return todo


default_colmap = {
    "camera_mode": "single",  # single | per_image (internet photos: one camera each)
    "camera_model": "SIMPLE_RADIAL",
    "camera_params": "",  # a prior "f,cx,cy,k" at the stored size, or empty
    "max_num_features": 8192,
    # one thread: a rebuilt reference is the same model. With every core COLMAP's mapper varies
    # from run to run, and on statue-of-liberty's look-alike sides by much (largest model 103
    # images in one build, 82 in another, from the same database)
    "num_threads": 1,
    # feature kinds whose points are added, triangulated with the model's cameras held fixed
    # (add_triangulated): COLMAP's own points are too few on some scenes
    "triangulate": [],
}


def colmap_reference(scene_dir: Path, out_dir: Path, conf: dict | None = None) -> Path:
    """``out_dir/reference.h5`` of a scene without ground truth: COLMAP's SIFT pipeline at the
    stored resolution (extraction, exhaustive matching and verification, incremental mapping;
    pycolmap on the CPU), its largest model converted. The work is kept in ``out_dir/colmap``
    (database, models), each step skipped when done and resumed when interrupted."""
    from .mapping import mapper_options

    conf = {**default_colmap, **(conf or {})}
    out_dir = Path(out_dir)
    path = out_dir / REFERENCE
    if path.is_file():
        return path
    images = Path(scene_dir) / "images"
    work = out_dir / "colmap"
    work.mkdir(parents=True, exist_ok=True)
    database, done = work / "database.db", work / "matched"
    t0, timings = time.time(), {}
    if not done.is_file():
        # no fresh start: COLMAP skips the images and pairs its database already holds, so a
        # killed run resumes where it stopped
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = conf["camera_model"]
        if conf["camera_params"]:
            reader.camera_params = conf["camera_params"]
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.max_num_features = int(conf["max_num_features"])
        mode = {"single": pycolmap.CameraMode.SINGLE, "per_image": pycolmap.CameraMode.PER_IMAGE}
        pycolmap.extract_features(
            database,
            images,
            camera_mode=mode[conf["camera_mode"]],
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        timings["features"] = time.time() - t0
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = 0
        pycolmap.match_exhaustive(
            database, verification_options=verification, device=pycolmap.Device.cpu
        )
        timings["matching"] = time.time() - t0 - timings["features"]
        done.write_text(json.dumps(timings))
    timings = json.loads(done.read_text())
    t1 = time.time()
    names = sorted(p.name for p in images.iterdir() if p.is_file())
    opts = mapper_options(len(names), 0, num_threads=int(conf["num_threads"]))
    models = pycolmap.incremental_mapping(database, images, work / "sparse", opts)
    timings["mapping"] = time.time() - t1
    if not models:
        raise GroupmatchError(f"COLMAP registered no model of {images}: no reference")
    sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
    rec = max(models.values(), key=lambda m: m.num_reg_images())
    by_name = {im.name: im for im in rec.images.values()}
    cameras, R, t, registered = [], np.zeros((len(names), 3, 3)), np.zeros((len(names), 3)), []
    for k, name in enumerate(names):
        im = by_name.get(name)
        registered.append(im is not None and im.has_pose)
        if registered[-1]:
            pose = im.cam_from_world()
            R[k], t[k] = pose.rotation.matrix(), pose.translation
            cameras.append(rec.cameras[im.camera_id])
        else:  # a placeholder camera: the image is marked unregistered
            cameras.append(next(iter(rec.cameras.values())))
    index = {name: k for k, name in enumerate(names)}
    point_ids = sorted(rec.points3D)
    X = np.array([rec.points3D[p].xyz for p in point_ids]).reshape(-1, 3)
    err = np.array([rec.points3D[p].error for p in point_ids])
    row = {p: r for r, p in enumerate(point_ids)}
    obs_image, obs_point, obs_xy = [], [], []
    for im in rec.images.values():
        for p2 in im.points2D:
            if p2.has_point3D():
                obs_image.append(index[im.name])
                obs_point.append(row[p2.point3D_id])
                obs_xy.append(p2.xy)
    obs_image, obs_point = np.asarray(obs_image), np.asarray(obs_point)
    lengths = np.bincount(obs_point, minlength=len(X))
    C = centres(R, t)
    ang = np.zeros(len(X))
    order = np.argsort(obs_point, kind="stable")
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for L in np.unique(lengths):  # triangulation angle per track length
        sel = np.flatnonzero(lengths == L)
        idx = order[starts[sel][:, None] + np.arange(L)]
        ang[sel] = triangulation_angles(X[sel], C[obs_image[idx]])
    stats = {
        "registered": int(sum(registered)),
        "images": len(names),
        "models": sizes,
        "points": len(X),
        "mean_track_length": float(lengths.mean()) if len(X) else 0.0,
        "mean_reprojection": float(err.mean()) if len(X) else 0.0,
        "median_angle": float(np.median(ang)) if len(X) else 0.0,
        "timings": timings,
        "seconds": time.time() - t0,
    }
    return write_reference(
        path, "colmap", names, cameras, R, t, registered, X, err, ang,
        obs_image, obs_point, np.asarray(obs_xy).reshape(-1, 2), stats,
    )  # fmt: skip


def write_reference(
    path, source, names, cameras, R, t, registered, X, err, ang, obs_image, obs_point, obs_xy, stats
) -> Path:
    """Write ``reference.h5`` (the module docstring's schema) atomically, replacing one that
    exists."""
    with atomic_h5(path) as fd:
        for key in list(fd):
            del fd[key]
        fd.attrs["source"] = source
        fd.attrs["names"] = json.dumps(list(names))
        fd.attrs["cameras"] = json.dumps([camera_dict(c) for c in cameras])
        fd.attrs["stats"] = json.dumps(stats)
        fd["R"], fd["t"] = np.asarray(R, np.float64), np.asarray(t, np.float64)
        fd["registered"] = np.asarray(registered, bool)
        fd["points3D"] = np.asarray(X, np.float64).reshape(-1, 3)
        fd["error"], fd["angle"] = np.asarray(err, np.float64), np.asarray(ang, np.float64)
        fd["obs_image"] = np.asarray(obs_image, np.int32)
        fd["obs_point"] = np.asarray(obs_point, np.int32)
        fd["obs_xy"] = np.asarray(obs_xy, np.float32).reshape(-1, 2)
    return Path(path)


def read_reference(path: Path) -> dict:
    """A ``reference.h5`` as a dict: the datasets as arrays, ``names``, ``cameras``
    (pycolmap), ``stats`` and ``source``."""
    path = Path(path)
    if not path.is_file():
        raise GroupmatchError(f"{path} does not exist: build the scene's reference first")
    with h5py.File(path, "r") as fd:
        out = {k: fd[k][()] for k in fd.keys()}
        out["names"] = json.loads(fd.attrs["names"])
        out["cameras"] = [camera_from_dict(c) for c in json.loads(fd.attrs["cameras"])]
        out["stats"] = json.loads(fd.attrs["stats"])
        out["source"] = str(fd.attrs["source"])
    return out


def point_ids_per_image(ref: dict) -> list[np.ndarray]:
    """Per image the ids (P_i,) of the reference points it observes."""
    n = len(ref["names"])
    order = np.argsort(ref["obs_image"], kind="stable")
    counts = np.bincount(ref["obs_image"], minlength=n)
    return np.split(ref["obs_point"][order].astype(np.int64), np.cumsum(counts)[:-1])


def reference_covisibility(ref: dict) -> np.ndarray:
    """(N, N) D2-Net co-visibility of the images from the reference points they observe (the
    pipeline's definition, ``tracks.track_covisibility``)."""
    from .tracks import track_covisibility

    return track_covisibility(point_ids_per_image(ref))


__all__ = [
    "REFERENCE",
    "colmap_reference",
    "default_colmap",
    "default_reference",
    "dlt",
    "epipolar_distance",
    "epipolar_matches",
    "gt_reference",
    "load_gt",
    "point_ids_per_image",
    "read_reference",
    "reference_covisibility",
    "triangulate_tracks",
    "view_pairs",
    "wide_baseline_subset",
    "write_reference",
]
