"""Validation metrics on labelled groups: match precision / recall and relative-pose AUC."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pycolmap
import torch

from ..evaluate import pose_auc, pose_error_deg
from .batching import group_batch, top_keypoints
from .homography import homography_error
from .records import scene_cameras

AUC_THRESHOLDS = (5, 10, 20)


def match_counts(matches0: np.ndarray, labels0: np.ndarray) -> tuple[int, int, int]:
    """(correct, predicted with a label, true matches) of one pair: matches0 (N,) index or -1,
    labels0 (N,) target index, -1 unmatched, -2 ignored. Predictions of ignored points do not
    count."""
    pred = matches0 >= 0
    labelled = pred & (labels0 != -2)
    correct = pred & (matches0 == labels0)
    return int(correct.sum()), int(labelled.sum()), int((labels0 >= 0).sum())


def _kept(x: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
    return x if keep is None else x[keep]


def relative_pose_error(
    x0: np.ndarray,
    x1: np.ndarray,
    cam0: pycolmap.Camera,
    cam1: pycolmap.Camera,
    R0: np.ndarray,
    t0: np.ndarray,
    R1: np.ndarray,
    t1: np.ndarray,
    max_error: float = 1.0,
    seed: int = 0,
) -> float:
    """max(rotation, translation-direction) error (degrees) of the essential-matrix pose from
    matched COLMAP pixels x0, x1 (K, 2) with the true cameras (seeded LO-RANSAC); inf when
    fewer than 5 matches or no estimate."""
    if len(x0) < 5:
        return float("inf")
    opts = pycolmap.RANSACOptions()
    opts.random_seed, opts.max_error = seed, max_error
    est = pycolmap.estimate_essential_matrix(
        x0.astype(np.float64), x1.astype(np.float64), cam0, cam1, opts
    )
    if est is None:
        return float("inf")
    pose = est["cam2_from_cam1"]
    return pose_error_deg(pose.rotation.matrix(), pose.translation, R0, t0, R1, t1)


def pair_error(scene: dict, s_idx: int, t_idx: int, x_s, x_t, size) -> float:
    """The error behind the AUC of one source-target pair from its matched pixels: relative
    pose (degrees, true cameras) on 3D scenes, mean corner error of the homography (pixels)
    on homography scenes."""
    if scene.get("kind") == "homography":
        H = scene["H"].numpy()
        return homography_error(x_s, x_t, H[s_idx], H[t_idx], size)
    R, t = scene["R"].numpy(), scene["t"].numpy()
    if "_cameras" not in scene:  # built once per scene record
        scene["_cameras"] = scene_cameras(scene)
    cams = scene["_cameras"]
    return relative_pose_error(
        x_s, x_t, cams[s_idx], cams[t_idx], R[s_idx], t[s_idx], R[t_idx], t[t_idx]
    )


def evaluate_groups(
    predict: Callable[[dict[str, torch.Tensor]], torch.Tensor],
    scenes: list[dict],
    max_groups: int | None = None,
    max_keypoints: int | None = None,
    spread: bool = False,
) -> dict[str, float]:
    """Metrics of ``predict`` (group inputs -> matches0 (M, N)) over the groups of ``scenes``
    (every scene's groups in turn, the first ``max_groups`` of that order), each image with its
    ``max_keypoints`` best keypoints. spread: take ``max_groups`` evenly spaced groups instead.
    The AUCs are of :func:`pair_error` (degrees or pixels): pass scenes of one kind. Look-alike
    sources (a group's ``lookalike`` flags: they see almost none of the target) have no pose to
    find: they stay out of the AUC, precision and recall, and ``lookalike_matches_per_pair``
    counts the matches predicted on them (false but for the few points they share)."""
    correct = predicted = positives = total = 0
    errors, lookalike_matches = [], []
    items = [(s, g) for s in scenes for g in s["groups"]]
    if spread and max_groups and len(items) > max_groups:
        items = [items[int(k)] for k in np.linspace(0, len(items) - 1, max_groups).round()]
    for scene, group in items[:max_groups]:
        data = group_batch(scene, group, max_keypoints)
        keep_t = top_keypoints(scene["features"][group["target"]]["scores"], max_keypoints)
        with torch.no_grad():
            m0 = predict(data).cpu().numpy()
        t_idx = group["target"]
        kt = _kept(scene["features"][t_idx]["keypoints"].numpy(), keep_t)
        size = scene["features"][t_idx]["image_size"].numpy()
        lookalike = group.get("lookalike") or [False] * len(group["sources"])
        for k, s_idx in enumerate(group["sources"]):
            lab = data["labels0"][k].numpy()
            mk = m0[k]
            if lookalike[k]:
                lookalike_matches.append(int((mk >= 0).sum()))
                continue
            c, p, n = match_counts(mk, lab)
            correct, predicted, positives = correct + c, predicted + p, positives + n
            total += int((mk >= 0).sum())
            keep_s = top_keypoints(scene["features"][s_idx]["scores"], max_keypoints)
            ks = _kept(scene["features"][s_idx]["keypoints"].numpy(), keep_s)
            sel = np.flatnonzero(mk >= 0)
            errors.append(pair_error(scene, s_idx, t_idx, ks[sel], kt[mk[sel]], size))
    aucs = pose_auc(np.array(errors), AUC_THRESHOLDS)
    out = {f"auc@{t}": a for t, a in zip(AUC_THRESHOLDS, aucs, strict=True)}
    out["precision"] = 100.0 * correct / max(predicted, 1)
    out["recall"] = 100.0 * correct / max(positives, 1)
    out["matches_per_pair"] = total / max(len(errors), 1)
    out["pairs"] = len(errors)
    if lookalike_matches:
        out["lookalike_matches_per_pair"] = float(np.mean(lookalike_matches))
        out["lookalike_pairs"] = len(lookalike_matches)
    return out
