"""Caching and batching of the group records of every source (:mod:`.records`).

:func:`load_splits` builds (or reuses) the label caches of each source that ``data.mix`` names,
through the source's ``build_split(conf, split, progress) -> cache paths``; :func:`group_batch`
turns one cached group into CoMatcher's inputs plus its labels. Imports the sources, never the
training loop or the metrics.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import torch

from ..errors import GroupmatchError
from ..io import read_features
from ..models.comatcher import group_inputs
from . import homography, real, synthetic
from .config import KINDS

SOURCES = {
    "synthetic": synthetic.build_split,
    "homography": homography.build_split,
    "real": real.build_split,
}
assert tuple(SOURCES) == KINDS


def load_scene(path: Path) -> dict:
    """A label cache written by a source's ``build_split`` (caches of 3D synthetic scenes from
    before ``kind`` was stored get it)."""
    scene = torch.load(path, weights_only=True)
    scene.setdefault("kind", "synthetic")
    if "scores" not in scene["features"][0]:  # caches from before scores were stored
        for name, f in zip(scene["names"], scene["features"], strict=True):
            f["scores"] = torch.from_numpy(
                read_features(Path(path).parent / "features.h5", name)["scores"]
            )
    return scene


def _numpy_feats(f: dict, keep: np.ndarray | None) -> dict[str, np.ndarray]:
    out = {k: v.numpy() for k, v in f.items() if k != "scores"}
    if keep is not None:
        out["keypoints"], out["descriptors"] = out["keypoints"][keep], out["descriptors"][keep]
    return out


def top_keypoints(scores: torch.Tensor, max_keypoints: int | None) -> np.ndarray | None:
    """Indices (in order) of the ``max_keypoints`` highest-scoring keypoints, None for all."""
    if max_keypoints is None or len(scores) <= max_keypoints:
        return None
    return np.sort(np.argsort(-scores.numpy(), kind="stable")[:max_keypoints])


def _remap(labels: np.ndarray, keep: np.ndarray | None, keep_other: np.ndarray | None, n_other):
    """Labels of the kept points into the kept points of the other image; a match whose
    partner was dropped becomes ignored (-2): the point is visible, just not detected."""
    lab = labels if keep is None else labels[keep]
    if keep_other is None:
        return lab
    inv = np.full(n_other, -1, np.int64)
    inv[keep_other] = np.arange(len(keep_other))
    mapped = np.where(lab >= 0, inv[lab.clip(min=0)], lab)
    return np.where((lab >= 0) & (mapped < 0), -2, mapped)


def group_batch(
    scene: dict,
    group: dict,
    max_keypoints: int | None = None,
    lookalike_negatives: bool = False,
) -> dict[str, torch.Tensor]:
    """CoMatcher inputs of one group plus its labels, padded like the inputs:
    ``labels0`` (M, N) long (-2 on padding), ``labels1`` (M, T) long. With ``max_keypoints``
    each image keeps only its highest-scoring keypoints (labels and tracks follow). With
    ``lookalike_negatives`` the ignored keypoints of a look-alike source (the group's
    ``lookalike`` flags), and the target's against it, are unmatched (-1)."""
    feats = scene["features"]
    t_idx = group["target"]
    keep_t = top_keypoints(feats[t_idx]["scores"], max_keypoints)
    keep_s = [top_keypoints(feats[s]["scores"], max_keypoints) for s in group["sources"]]
    n_t = len(feats[t_idx]["keypoints"])
    target = _numpy_feats(feats[t_idx], keep_t)
    sources = [_numpy_feats(feats[s], k) for s, k in zip(group["sources"], keep_s, strict=True)]
    tracks = [
        t.numpy() if k is None else t.numpy()[k]
        for t, k in zip(group["track_ids"], keep_s, strict=True)
    ]
    data = group_inputs(target, sources, tracks)
    m, n = data["keypoints_s"].shape[:2]
    negatives = (group.get("lookalike") or [False] * m) if lookalike_negatives else [False] * m
    labels0 = torch.full((m, n), -2, dtype=torch.long)
    labels1 = []
    for k, s in enumerate(group["sources"]):
        raw0, raw1 = group["labels0"][k].numpy(), group["labels1"][k].numpy()
        if negatives[k]:  # before the keypoints are cut: a dropped partner stays ignored
            raw0, raw1 = np.where(raw0 == -2, -1, raw0), np.where(raw1 == -2, -1, raw1)
        lab0 = _remap(raw0, keep_s[k], keep_t, n_t)
        labels0[k, : len(lab0)] = torch.from_numpy(lab0)
        n_s = len(feats[s]["keypoints"])
        labels1.append(torch.from_numpy(_remap(raw1, keep_t, keep_s[k], n_s)))
    data["labels0"] = labels0
    data["labels1"] = torch.stack(labels1)
    return data


def pair_weights(group: dict, lookalike_weight: float = 1.0) -> torch.Tensor:
    """(M,) float: the weight of each source's pair in its group's loss, ``lookalike_weight``
    for a look-alike source (the group's ``lookalike`` flags), 1 for the others (the config
    checks the weight: ``config.AT_LEAST``)."""
    flags = group.get("lookalike") or [False] * len(group["sources"])
    return torch.tensor([lookalike_weight if f else 1.0 for f in flags], dtype=torch.float32)


def data_stats(scenes: list[dict]) -> dict:
    """Counts for the model card: scenes, images, groups, mean keypoints and labels per pair."""
    groups = [g for s in scenes for g in s["groups"]]
    pos = [int((lab >= 0).sum()) for g in groups for lab in g["labels0"]]
    neg = [int((lab == -1).sum()) for g in groups for lab in g["labels0"]]
    tracked = [float((t >= 0).float().mean()) for g in groups for t in g["track_ids"]]
    kpts = [len(f["keypoints"]) for s in scenes for f in s["features"]]
    return {
        "scenes": len(scenes),
        "images": len(kpts),
        "groups": len(groups),
        "pairs": len(pos),
        "mean_keypoints": float(np.mean(kpts)) if kpts else 0.0,
        "mean_true_matches": float(np.mean(pos)) if pos else 0.0,
        "mean_unmatched": float(np.mean(neg)) if neg else 0.0,
        "mean_tracked_fraction": float(np.mean(tracked)) if tracked else 0.0,
    }


def source_mix(dconf: dict) -> dict[str, float]:
    """``data.mix``: each source's share of the training groups (synthetic alone if unset)."""
    return dconf.get("mix") or {"synthetic": 1.0}


def cache_dirs(dconf: dict) -> list[Path]:
    """The folders whose label caches :func:`load_splits` may write: ``data.root`` (synthetic
    and homography groups) and ``data.real.cache`` when ``data.mix`` uses them."""
    mix = source_mix(dconf)
    dirs = []
    if mix.get("synthetic", 0) > 0 or mix.get("homography", 0) > 0:
        dirs.append(Path(dconf["root"]))
    if mix.get("real", 0) > 0:
        dirs.append(Path(real.real_conf(dconf)["cache"]))
    return dirs


def load_splits(dconf: dict, split: str, progress: bool) -> dict[str, list[dict]]:
    """The scenes of ``split`` by kind (``synthetic``, ``homography``, ``real``); a kind whose
    share in ``data.mix`` is 0 is not built."""
    mix = source_mix(dconf)
    unknown = set(mix) - set(SOURCES)
    if unknown:
        raise GroupmatchError(
            f"data.mix: unknown sources {sorted(unknown)} (expected {', '.join(SOURCES)})"
        )
    return {
        kind: [load_scene(p) for p in build(dconf, split, progress)]
        for kind, build in SOURCES.items()
        if mix.get(kind, 0) > 0
    }


if __name__ == "__main__":  # python -m groupmatch.training.batching CONFIG [train|val ...]
    from .config import load_config

    torch.set_num_threads(int(os.environ.get("GM_THREADS", "1")))
    dconf = load_config(sys.argv[1])["data"]
    for name in sys.argv[2:] or ["val", "train"]:
        load_splits(dconf, name, progress=True)
