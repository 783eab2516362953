"""Evaluation of a model against ground truth: alignment by camera centres, rotation and centre
errors, and the AUC of the relative-pose error over all image pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from .errors import GroupmatchError
from .mapping import model_stats

AUC_THRESHOLDS = (5.0, 10.0, 20.0)


def load_model(path: Path | str, what: str) -> pycolmap.Reconstruction:
    path = Path(path)
    if not path.is_dir():
        raise GroupmatchError(f"{what} {path} is not a folder: pass a COLMAP model folder")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception:
        raise GroupmatchError(
            f"{what} {path} is not a COLMAP model (cameras, images, points3D .bin or .txt)"
        ) from None


def model_covisibility(model: pycolmap.Reconstruction | Path | str, names: list[str]) -> np.ndarray:
    """(N, N) float32 D2-Net overlap of the images ``names`` in a COLMAP model: shared 3D points
    over the smaller image's points (``tracks.track_covisibility``); 0 for an unregistered image.
    The reference the overlap stage's estimate is calibrated against."""
    from .tracks import track_covisibility

    if not isinstance(model, pycolmap.Reconstruction):
        model = load_model(model, "model")
    by_name = {im.name: im for im in model.images.values()}
    points = []
    for name in names:
        image = by_name.get(name)
        ids = [p.point3D_id for p in image.points2D if p.has_point3D()] if image else []
        points.append(np.asarray(ids, np.int64))
    return track_covisibility(points)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices (..., 3, 3) in degrees."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors (..., 3) in degrees (nan when either is zero)."""
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (a * b).sum(-1) / (na * nb)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def pose_auc(errors: np.ndarray, thresholds=AUC_THRESHOLDS) -> list[float]:
    """Area under the recall curve of ``errors`` up to each threshold, in percent.

    Infinite (or nan) errors count as failures."""
    errors = np.sort(np.nan_to_num(np.asarray(errors, float), nan=np.inf))
    n = len(errors)
    if n == 0:
        return [0.0 for _ in thresholds]
    recall = np.arange(1, n + 1) / n
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [t]])
        aucs.append(float(np.trapezoid(r, x=e) / t * 100))
    return aucs


def pose_error_deg(
    R_rel: np.ndarray,
    t_rel: np.ndarray,
    R0: np.ndarray,
    t0: np.ndarray,
    R1: np.ndarray,
    t1: np.ndarray,
) -> float:
    """max(rotation, translation-direction) error in degrees of an estimated relative pose
    (R_rel, t_rel: cam1_from_cam0) against the true cam_from_world poses of the two views."""
    R_gt = R1 @ R0.T
    t_gt = t1 - R_gt @ t0
    err_r = rotation_angle_deg(R_rel.T @ R_gt)
    err_t = vector_angle_deg(np.asarray(t_rel), t_gt)
    return float(max(err_r, np.nan_to_num(err_t, nan=180.0)))


def relative_pose_errors(
    R_est: dict[str, np.ndarray],
    t_est: dict[str, np.ndarray],
    R_gt: dict[str, np.ndarray],
    t_gt: dict[str, np.ndarray],
) -> np.ndarray:
    """max(rotation, translation-direction) error in degrees for every pair of ground-truth
    images (cam_from_world poses); a pair with an image missing from the estimate is inf."""
    names = sorted(R_gt)
    errs = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if a not in R_est or b not in R_est:
                errs.append(np.inf)
                continue
            Re = R_est[b] @ R_est[a].T
            te = t_est[b] - Re @ t_est[a]
            errs.append(pose_error_deg(Re, te, R_gt[a], t_gt[a], R_gt[b], t_gt[b]))
    return np.array(errs)


def poses(rec: pycolmap.Reconstruction, registered_only: bool = True):
    R, t, C = {}, {}, {}
    for image in rec.images.values():
        if registered_only and not image.has_pose:
            continue
        pose = image.cam_from_world()
        R[image.name] = pose.rotation.matrix()
        t[image.name] = np.asarray(pose.translation)
        C[image.name] = np.asarray(image.projection_center())
    return R, t, C


def _examples(rec: pycolmap.Reconstruction, count: int = 2) -> str:
    names = sorted(image.name for image in rec.images.values())
    return ", ".join(names[:count]) + (", ..." if len(names) > count else "") if names else "none"


def evaluate(model_dir: Path | str, gt_dir: Path | str) -> dict:
    """Metrics of the model in ``model_dir`` against the ground truth in ``gt_dir``.

    Keys: ``registered``, ``total`` (images of the ground truth), ``num_points3D``,
    ``mean_track_length``, ``mean_reproj_error``, ``rot_err_median_deg``, ``rot_err_max_deg``,
    ``rot_err_above_30deg`` (how many registered images are that far off: misplaced, not noisy)
    and ``images_above_30deg`` (their names, sorted),
    ``center_err_median`` (relative to the spread of the true centres), ``auc5``, ``auc10``,
    ``auc20`` (percent). Rotation and centre errors are over the registered images after a
    similarity alignment by camera centres; unregistered images count as failures in the AUC.
    """
    model = load_model(model_dir, "model")
    gt = load_model(gt_dir, "ground truth")
    R_gt, t_gt, C_gt = poses(gt, registered_only=False)
    R_est, t_est, C_est = poses(model)
    R_est = {k: v for k, v in R_est.items() if k in R_gt}
    common = sorted(R_est)
    if not set(R_gt) & {image.name for image in model.images.values()}:
        raise GroupmatchError(
            f"model {model_dir} and ground truth {gt_dir} share no image name (model: "
            f"{_examples(model)}; ground truth: {_examples(gt)}): pass the ground truth of "
            "these images"
        )
    stats = model_stats(model, len(R_gt))
    stats["registered"] = len(common)
    centres = np.stack(list(C_gt.values()))
    spread = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1))) or 1.0

    rot_err = center_err = np.array([np.inf])
    if len(common) >= 3:
        pycolmap.set_random_seed(0)  # the alignment's RANSAC: the same numbers on every call
        sim = pycolmap.align_reconstructions_via_proj_centers(model, gt, 0.1 * spread)
        if sim is None:  # a loose threshold still aligns a poor model, so it gets scored
            sim = pycolmap.align_reconstructions_via_proj_centers(model, gt, 10 * spread)
        if sim is not None:
            R_sim = np.asarray(sim.rotation.matrix())
            rot_err = np.array([rotation_angle_deg(R_est[n] @ R_sim.T @ R_gt[n].T) for n in common])
            aligned = {
                n: sim.scale * R_sim @ C_est[n] + np.asarray(sim.translation) for n in common
            }
            center_err = np.array([np.linalg.norm(aligned[n] - C_gt[n]) for n in common]) / spread
    aucs = pose_auc(relative_pose_errors(R_est, t_est, R_gt, t_gt))
    far = None  # no alignment, no count
    if np.isfinite(rot_err).all():
        far = sorted(n for n, e in zip(common, rot_err, strict=True) if e > 30)
    stats.update(
        rot_err_median_deg=float(np.median(rot_err)),
        rot_err_max_deg=float(np.max(rot_err)),
        rot_err_above_30deg=None if far is None else len(far),
        images_above_30deg=far,
        center_err_median=float(np.median(center_err)),
        auc5=aucs[0],
        auc10=aucs[1],
        auc20=aucs[2],
    )
    return stats
