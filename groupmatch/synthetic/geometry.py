"""Ground truth for scenes with depth: COLMAP text models, reprojection and true matches.

Pixel convention as COLMAP: the centre of the top-left pixel is (0.5, 0.5), so pixel (col, row)
of a depth map holds the depth of the ray through (col + 0.5, row + 0.5). Poses are
``cam_from_world``: ``x_cam = R @ x_world + t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import GroupmatchError

DEFAULT_REL_TOL = 0.01


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """(4,) COLMAP quaternion (w, x, y, z) with w >= 0."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def qvec_to_rotmat(q: Sequence[float]) -> np.ndarray:
    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def write_colmap_text(
    gt_dir: Path, K: np.ndarray, width: int, height: int, poses: list, names: list[str]
) -> None:
    """One shared PINHOLE camera and the ``cam_from_world`` poses (R, t) of ``names``."""
    gt_dir.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    (gt_dir / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n"
        f"1 PINHOLE {width} {height} {fx:.17g} {fy:.17g} {cx:.17g} {cy:.17g}\n"
    )
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(names)}, mean observations per image: 0",
    ]
    for k, ((R, t), name) in enumerate(zip(poses, names, strict=True)):
        q = rotmat_to_qvec(R)
        vals = " ".join(f"{v:.17g}" for v in (*q, *t))
        lines += [f"{k + 1} {vals} 1 {name}", ""]
    (gt_dir / "images.txt").write_text("\n".join(lines) + "\n")
    (gt_dir / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n"
    )


def _intrinsics(model: str, params: list[float]) -> np.ndarray:
    if model == "PINHOLE":
        fx, fy, cx, cy = params[:4]
    elif model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx, cx, cy = params[:3]
        fy = fx
    elif model in ("OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = params[:4]
    else:
        raise GroupmatchError(f"Unsupported camera model {model} in ground truth.")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _data_lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def load_depth(path: Path) -> np.ndarray:
    """(H, W) float32 z-depth map written by :func:`groupmatch.synthetic.synthesize`."""
    return np.load(path)


def load_ground_truth(scene_dir: Path | str) -> dict[str, dict]:
    """Per image name: ``K`` (3, 3), ``R`` (3, 3), ``t`` (3,) cam_from_world, ``width``,
    ``height``, ``depth_path`` (Path or None) and ``depth`` (a callable that loads the (H, W)
    float32 depth map, or None when the scene has no depth).

    Reads ``scene_dir/gt/{cameras,images}.txt``; depth maps are ``scene_dir/depth/<stem>.npy``.
    """
    scene_dir = Path(scene_dir)
    gt = scene_dir / "gt"
    if not (gt / "cameras.txt").is_file() or not (gt / "images.txt").is_file():
        raise GroupmatchError(f"No COLMAP text ground truth in {gt} (cameras.txt, images.txt).")
    cameras = {}
    for line in _data_lines(gt / "cameras.txt"):
        if line.strip():
            cid, model, w, h, *params = line.split()
            cameras[int(cid)] = (_intrinsics(model, [float(p) for p in params]), int(w), int(h))
    out: dict[str, dict] = {}
    lines = _data_lines(gt / "images.txt")
    # Two lines per image: the pose line, then the (possibly empty) 2D points line.
    for line in lines[0::2]:
        if not line.strip():
            continue
        fields = line.split()
        q, tvec = [float(v) for v in fields[1:5]], np.array([float(v) for v in fields[5:8]])
        K, w, h = cameras[int(fields[8])]
        name = " ".join(fields[9:])
        depth_path = scene_dir / "depth" / (Path(name).stem + ".npy")
        has_depth = depth_path.is_file()
        out[name] = {
            "K": K,
            "R": qvec_to_rotmat(q),
            "t": tvec,
            "width": w,
            "height": h,
            "depth_path": depth_path if has_depth else None,
            "depth": (lambda p=depth_path: load_depth(p)) if has_depth else None,
        }
    return out


PLANAR_TOL = 1e-3


def _neighbours(depth: np.ndarray, uv: np.ndarray):
    """Depth around COLMAP pixel positions uv (N, 2).

    Returns the 2x2 samples (N, 4) float64 (order: top-left, top-right, bottom-left,
    bottom-right), their bilinear weights (N, 4), and whether inverse depth is planar there:
    the second differences of the 4x4 neighbourhood through the 2x2 cell vanish, which holds on
    one plane and fails at depth edges (even grid-aligned ones).
    """
    h, w = depth.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs = np.clip(x0[:, None] + np.arange(-1, 3), 0, w - 1)  # (N, 4) columns x0-1 .. x0+2
    ys = np.clip(y0[:, None] + np.arange(-1, 3), 0, h - 1)
    patch = depth[ys[:, :, None], xs[:, None, :]].astype(np.float64)  # (N, 4 rows, 4 cols)
    d4 = patch[:, 1:3, 1:3].reshape(-1, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / patch
        ddx = inv[:, 1:3, :-2] - 2 * inv[:, 1:3, 1:-1] + inv[:, 1:3, 2:]
        ddy = inv[:, :-2, 1:3] - 2 * inv[:, 1:-1, 1:3] + inv[:, 2:, 1:3]
        scale = inv[:, 1:3, 1:3].mean((1, 2))
        curv = np.maximum(np.abs(ddx).max((1, 2)), np.abs(ddy).max((1, 2)))
        planar = curv <= PLANAR_TOL * scale
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return d4, wts, planar


def _edge_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) depth at uv from the pixel containing it, extrapolated along the plane of that pixel.

    Per axis, the inverse-depth slope comes from the side (backward or forward) whose two
    consecutive differences agree best, i.e. that stays on the pixel's surface (ENO-style);
    without a consistent side the pixel's own depth is used.
    """
    h, w = depth.shape
    col = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_p = 1.0 / depth[row, col].astype(np.float64)
        out = inv_p.copy()
        for axis, offset in ((0, uv[:, 0] - col - 0.5), (1, uv[:, 1] - row - 0.5)):
            steps = np.arange(-2, 3)
            if axis == 0:
                cc = np.clip(col[:, None] + steps, 0, w - 1)
                line = 1.0 / depth[row[:, None], cc].astype(np.float64)
            else:
                rr = np.clip(row[:, None] + steps, 0, h - 1)
                line = 1.0 / depth[rr, col[:, None]].astype(np.float64)
            diff = np.diff(line, axis=1)  # (N, 4): [-2,-1], [-1,0], [0,1], [1,2]
            back_bad = np.abs(diff[:, 1] - diff[:, 0])
            fwd_bad = np.abs(diff[:, 2] - diff[:, 3])
            slope = np.where(back_bad <= fwd_bad, diff[:, 1], diff[:, 2])
            ok = np.minimum(back_bad, fwd_bad) <= PLANAR_TOL * inv_p
            out += np.where(ok & np.isfinite(slope), slope * offset, 0.0)
        z = 1.0 / out
    return np.where(np.isfinite(z) & (z > 0), z, 1.0 / inv_p)


def _depth_at(depth: np.ndarray, uv: np.ndarray):
    """(N,) depth at uv, (N,) planar mask and the (N, 4) neighbours; see :func:`sample_depth`."""
    d4, wts, planar = _neighbours(depth, uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        interp = 1.0 / np.sum(wts / d4, -1)
    planar &= np.isfinite(interp)
    z = interp.copy()
    if not planar.all():
        z[~planar] = _edge_depth(depth, uv[~planar])
    return z, planar, d4


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) depth at COLMAP pixel positions uv (N, 2).

    Inverse depth is interpolated bilinearly where it is planar around uv (exact on the planar
    surfaces of synthetic scenes); near depth edges it is extrapolated from the pixel that
    contains uv along that pixel's surface (see :func:`_edge_depth`).
    Positions outside the image get ``inf``.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    h, w = depth.shape
    z, _, _ = _depth_at(depth, uv)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return np.where(inside, z, np.inf)


def unproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """(N, 3) world points of COLMAP pixel positions uv (N, 2) at z-depths z (N,)."""
    rays = np.linalg.solve(K, np.c_[uv, np.ones(len(uv))].T).T
    return ((rays * z[:, None]) - t) @ R


def project(X: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """COLMAP pixel positions (N, 2) and z-depths (N,) of world points X (N, 3)."""
    cam = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ K.T)[:, :2] / cam[:, 2:]
    return uv, cam[:, 2]


def _lift(kpts, depth, K, R, t):
    """World points (N, 3) of keypoints (N, 2) and the mask of those with a finite depth."""
    z = sample_depth(depth, kpts)
    valid = np.isfinite(z) & (z > 0)
    return unproject(kpts, np.where(valid, z, 1.0), K, R, t), valid


def _visible(X, valid, K, R, t, depth, rel_tol):
    """Positions (N, 2) of world points X in a camera and whether the depth map there agrees."""
    uv, z = project(X, K, R, t)
    uv[~valid] = np.nan
    h, w = depth.shape
    with np.errstate(invalid="ignore"):
        inside = valid & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
        inside &= uv[:, 1] < h
    visible = np.zeros(len(uv), bool)
    if inside.any():
        zd, _, _ = _depth_at(depth, uv[inside])
        visible[inside] = np.abs(z[inside] - zd) <= rel_tol * z[inside]
    return uv, visible


def project_keypoints(
    kpts_i: np.ndarray,
    depth_i: np.ndarray,
    K_i: np.ndarray,
    R_i: np.ndarray,
    t_i: np.ndarray,
    K_j: np.ndarray,
    R_j: np.ndarray,
    t_j: np.ndarray,
    depth_j: np.ndarray,
    rel_tol: float = DEFAULT_REL_TOL,
) -> tuple[np.ndarray, np.ndarray]:
    """Where keypoints of image i land in image j.

    kpts_i (N, 2) COLMAP pixel positions in i; depth_i, depth_j (H, W) z-depth maps; the depth
    at a keypoint comes from :func:`sample_depth`.
    Returns positions (N, 2) in j (NaN where i has no finite depth) and visible (N,) bool:
    in front of camera j, inside image j, and not occluded: the projected depth agrees within
    ``rel_tol`` (relative) with j's depth there (:func:`sample_depth`), i.e. the point lies on
    the surface that j's pixel at that position sees.
    """
    kpts_i = np.asarray(kpts_i, np.float64).reshape(-1, 2)
    X, valid = _lift(kpts_i, depth_i, K_i, R_i, t_i)
    return _visible(X, valid, K_j, R_j, t_j, depth_j, rel_tol)


def true_matches(
    kpts_i: np.ndarray,
    kpts_j: np.ndarray,
    depth_i: np.ndarray,
    K_i: np.ndarray,
    R_i: np.ndarray,
    t_i: np.ndarray,
    K_j: np.ndarray,
    R_j: np.ndarray,
    t_j: np.ndarray,
    depth_j: np.ndarray,
    match_px: float = 3.0,
    unmatched_px: float = 5.0,
    rel_tol: float = DEFAULT_REL_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth labels for keypoints kpts_i (N, 2) and kpts_j (M, 2) (COLMAP pixels).

    The symmetric reprojection error of a pair (a, b) is the larger of |P_ij(a) - b| and
    |P_ji(b) - a|, infinite if either point is not visible in the other image. A pair is a match
    if it is a mutual nearest neighbour with error < ``match_px``. A keypoint is unmatched if it
    is not matched and either occluded / out of view or farther than ``unmatched_px`` from every
    keypoint of the other image; the rest are ignored.

    Returns matches (K, 2) int64 index pairs, unmatched_i (U,) and unmatched_j (V,) int64 indices.
    """
    kpts_i = np.asarray(kpts_i, np.float64).reshape(-1, 2)
    kpts_j = np.asarray(kpts_j, np.float64).reshape(-1, 2)
    p_ij, vis_ij = project_keypoints(
        kpts_i, depth_i, K_i, R_i, t_i, K_j, R_j, t_j, depth_j, rel_tol
    )
    p_ji, vis_ji = project_keypoints(
        kpts_j, depth_j, K_j, R_j, t_j, K_i, R_i, t_i, depth_i, rel_tol
    )
    return labels_from_projections(
        kpts_i, kpts_j, p_ij, vis_ij, p_ji, vis_ji, match_px, unmatched_px
    )


def labels_from_projections(
    kpts_i: np.ndarray,
    kpts_j: np.ndarray,
    p_ij: np.ndarray,
    vis_ij: np.ndarray,
    p_ji: np.ndarray,
    vis_ji: np.ndarray,
    match_px: float = 3.0,
    unmatched_px: float = 5.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`true_matches`'s labels from the keypoints (N, 2), (M, 2), their projections into
    the other image p_ij (N, 2), p_ji (M, 2) and whether they are visible there (bool)."""
    kpts_i = np.asarray(kpts_i, np.float64).reshape(-1, 2)
    kpts_j = np.asarray(kpts_j, np.float64).reshape(-1, 2)
    n, m = len(kpts_i), len(kpts_j)
    if n == 0 or m == 0:
        return np.zeros((0, 2), np.int64), np.arange(n), np.arange(m)
    e_ij = np.linalg.norm(p_ij[:, None] - kpts_j[None], axis=-1)
    e_ji = np.linalg.norm(p_ji[None, :] - kpts_i[:, None], axis=-1)
    err = np.maximum(e_ij, e_ji)
    err[~vis_ij] = np.inf
    err[:, ~vis_ji] = np.inf
    err = np.where(np.isnan(err), np.inf, err)
    nn_i, nn_j = err.argmin(1), err.argmin(0)
    a = np.arange(n)
    mutual = (nn_j[nn_i] == a) & (err[a, nn_i] < match_px)
    matches = np.stack([a[mutual], nn_i[mutual]], -1).astype(np.int64)
    matched_i = np.zeros(n, bool)
    matched_i[matches[:, 0]] = True
    matched_j = np.zeros(m, bool)
    matched_j[matches[:, 1]] = True
    far_i = ~vis_ij | (err.min(1) > unmatched_px)
    far_j = ~vis_ji | (err.min(0) > unmatched_px)
    unmatched_i = np.flatnonzero(~matched_i & far_i)
    unmatched_j = np.flatnonzero(~matched_j & far_j)
    return matches, unmatched_i.astype(np.int64), unmatched_j.astype(np.int64)


def true_matches_from_gt(
    gt: dict[str, dict], name_i: str, name_j: str, kpts_i: np.ndarray, kpts_j: np.ndarray, **kwargs
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`true_matches` for two images of a :func:`load_ground_truth` dict."""
    depth_i, cam_i, cam_j, depth_j = _pair_geometry(gt, name_i, name_j)
    return true_matches(kpts_i, kpts_j, depth_i, *cam_i, *cam_j, depth_j, **kwargs)


def project_keypoints_from_gt(
    gt: dict[str, dict], name_i: str, name_j: str, kpts_i: np.ndarray, **kwargs
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_keypoints` for two images of a :func:`load_ground_truth` dict."""
    depth_i, cam_i, cam_j, depth_j = _pair_geometry(gt, name_i, name_j)
    return project_keypoints(kpts_i, depth_i, *cam_i, *cam_j, depth_j, **kwargs)


def _pair_geometry(gt: dict[str, dict], name_i: str, name_j: str):
    """Depth of i, (K, R, t) of i and of j, depth of j, as the functions above take them."""
    a, b = gt[name_i], gt[name_j]
    if a["depth"] is None or b["depth"] is None:
        raise GroupmatchError(f"No depth maps for {name_i} / {name_j}: true matches need depth.")
    return a["depth"](), (a["K"], a["R"], a["t"]), (b["K"], b["R"], b["t"]), b["depth"]()


def visibility_counts(
    depths: list[np.ndarray],
    Ks: list,
    Rs: list,
    ts: list,
    stride: int = 4,
    rel_tol: float = DEFAULT_REL_TOL,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface samples (pixels on a grid with ``stride``) of each image and where they are seen.

    Returns ``counts`` (N, N) int64, the samples of image i visible in image j (diagonal: all of
    i's samples), ``seen`` (N,) the samples of i visible in at least one other image, and
    ``total`` (N,) the samples of i."""
    n = len(depths)
    counts = np.zeros((n, n), np.int64)
    seen = np.zeros(n, np.int64)
    for i in range(n):
        h, w = depths[i].shape
        cols, rows = np.meshgrid(
            np.arange(stride // 2, w, stride), np.arange(stride // 2, h, stride)
        )
        uv = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1).astype(np.float64)
        X, valid = _lift(uv, depths[i], Ks[i], Rs[i], ts[i])
        anywhere = np.zeros(len(uv), bool)
        counts[i, i] = len(uv)
        for j in range(n):
            if j != i:
                _, vis = _visible(X, valid, Ks[j], Rs[j], ts[j], depths[j], rel_tol)
                counts[i, j] = vis.sum()
                anywhere |= vis
        seen[i] = anywhere.sum()
    return counts, seen, np.diag(counts).copy()


def overlap_matrix(*args, **kwargs) -> np.ndarray:
    """(N, N) float32 co-visibility: O[i, j] is the fraction of image i's pixels (on a grid with
    ``stride``) that are visible in image j. Diagonal 1; not symmetric in general. Arguments as
    :func:`visibility_counts`."""
    counts, _, total = visibility_counts(*args, **kwargs)
    return pixel_overlap(counts, total)


def pixel_overlap(counts: np.ndarray, total: np.ndarray) -> np.ndarray:
    """:func:`overlap_matrix` from :func:`visibility_counts`."""
    out = (counts / np.maximum(total, 1)[:, None]).astype(np.float32)
    np.fill_diagonal(out, 1.0)
    return out


def covisibility_from_counts(counts: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(N, N) float32, the D2-Net overlap of dense surface samples: the samples two images
    share, ``(counts[i, j] + counts[j, i]) / 2``, over the smaller of the two images' samples
    that some other image sees (a reconstruction's points need two views). Symmetric,
    diagonal 1: the truth that ``tracks.track_covisibility`` estimates from features."""
    shared = (counts + counts.T) / 2
    out = shared / np.maximum(np.minimum.outer(seen, seen), 1)
    out = np.clip(out, 0.0, 1.0).astype(np.float32)
    np.fill_diagonal(out, 1.0)
    return out
