"""The group record every training data source yields, and the helpers that build one.

A source (:mod:`.synthetic`, :mod:`.homography`, :mod:`.real`) writes per scene a label cache
``groups.pt`` (loadable with ``weights_only=True``) of one shape::

    kind         "synthetic" | "homography" | "real"
    names        image names
    features     per image: keypoints (N_i, 2) COLMAP pixels, descriptors (N_i, D),
                 image_size (2,) (w, h), scores (N_i,)
    groups       per group: target (int), sources (list of int),
                 labels0 per source (N_s,) long: target keypoint, -1 unmatched, -2 ignored
                 labels1 per source (N_t,) long: source keypoint, -1 unmatched, -2 ignored
                 track_ids per source (N_s,) long: intra-group track of each keypoint or -1
                 lookalike per source bool (real groups; optional): a view the pipeline
                 matches with the target that sees (almost) none of it: its labels are
                 unmatched or ignored but for the few points they share

plus what its metric needs: ``R`` (N, 3, 3) and ``t`` (N, 3) cam_from_world poses with ``K``
(3, 3) (one pinhole camera) or ``cameras`` (per image: model, width, height, params, COLMAP's
models) on 3D scenes; ``H`` (N, 3, 3) on homography scenes. This module imports no source.
"""

from __future__ import annotations

import io
from collections.abc import Callable

import numpy as np
import pycolmap
import torch

from ..io import atomic_write
from ..tracks import build_tracks

CACHE = "groups.pt"


def label_vectors(
    matches: np.ndarray, unmatched0: np.ndarray, unmatched1: np.ndarray, n0: int, n1: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-keypoint labels (n0,), (n1,) int64: the matched index in the other image, -1 for
    unmatched, -2 for ignored."""
    lab0, lab1 = np.full(n0, -2, np.int64), np.full(n1, -2, np.int64)
    lab0[unmatched0], lab1[unmatched1] = -1, -1
    lab0[matches[:, 0]], lab1[matches[:, 1]] = matches[:, 1], matches[:, 0]
    return lab0, lab1


def pick_groups(
    overlap: np.ndarray,
    rng: np.random.Generator,
    num_sources: tuple[int, int],
    bounds: tuple[float, float],
    per_target: int = 1,
) -> list[tuple[int, list[int]]]:
    """Groups (target, sources): sources whose mutual overlap with the target
    (min of O[t, s] and O[s, t]) lies in ``bounds``, M drawn from ``num_sources`` (inclusive)."""
    n = len(overlap)
    mutual = np.minimum(overlap, overlap.T)
    groups = []
    for t in range(n):
        cand = [s for s in range(n) if s != t and bounds[0] <= mutual[t, s] <= bounds[1]]
        for _ in range(per_target):
            m = int(rng.integers(num_sources[0], num_sources[1] + 1))
            if len(cand) < m:
                break
            groups.append((t, sorted(int(s) for s in rng.choice(cand, m, replace=False))))
    return groups


def lookalike_groups(
    covisibility: np.ndarray,
    matched: np.ndarray,
    rng: np.random.Generator,
    num_sources: tuple[int, int],
    bounds: tuple[float, float],
    count: int,
    max_covisibility: float = 0.02,
) -> list[tuple[int, list[int], list[bool]]]:
    """Groups (target, sources, flags: which sources are look-alikes) as the pipeline forms
    them where it goes wrong: a pair it matches (``matched`` (N, N) bool, its ``pairs.txt``)
    whose true ``covisibility`` (mutual, as :func:`pick_groups`) stays at most
    ``max_covisibility`` (the opposite side of a symmetric object, taken for the same), with
    the look-alike s a source. The other sources (M - 1, as many as there are) are views
    co-visible with s within ``bounds`` that the pipeline also matches with the target, as a
    group of co-visible views would meet it; each is flagged when it sees none of the target
    either. At most ``count`` groups, from as many (target, look-alike) pairs drawn without
    replacement, each group once."""
    n = len(covisibility)
    mutual = np.minimum(covisibility, covisibility.T)
    matched = matched | matched.T
    unseen = mutual <= max_covisibility
    pairs = np.argwhere(matched & unseen & ~np.eye(n, dtype=bool))
    if len(pairs) > count:
        pairs = pairs[np.sort(rng.choice(len(pairs), count, replace=False))]
    groups = []
    for t, s in pairs.tolist():  # plain ints: the records load with weights_only
        cand = [u for u in range(n) if u not in (t, s) and matched[t, u]
                and bounds[0] <= mutual[s, u] <= bounds[1]]  # fmt: skip
        m = int(rng.integers(num_sources[0], num_sources[1] + 1))
        others = rng.choice(cand, min(m - 1, len(cand)), replace=False) if cand else []
        sources = sorted([s, *(int(u) for u in others)])
        group = (t, sources, [bool(unseen[t, u]) for u in sources])
        if group not in groups:
            groups.append(group)
    return groups


def label_group(
    feats: list[dict], target: int, sources: list[int], labels, source_tracks=None
) -> dict:
    """One cached group: labels of each source against the target and the sources' tracks.
    ``labels(i, j)`` gives (matches, unmatched_i, unmatched_j); ``source_tracks(sources)`` the
    sources' track ids (None: tracks of the true matches among the sources)."""
    lab0s, lab1s = [], []
    n_t = len(feats[target]["keypoints"])
    for s in sources:
        mt, u0, u1 = labels(s, target)
        l0, l1 = label_vectors(mt, u0, u1, len(feats[s]["keypoints"]), n_t)
        lab0s.append(torch.from_numpy(l0))
        lab1s.append(torch.from_numpy(l1))
    m = len(sources)
    if source_tracks is None:
        src_matches = {
            (a, b): labels(sources[a], sources[b])[0] for a in range(m) for b in range(a + 1, m)
        }
        track_ids = build_tracks([len(feats[s]["keypoints"]) for s in sources], src_matches)
    else:
        track_ids = source_tracks(sources)
    return {
        "target": target,
        "sources": list(sources),
        "labels0": lab0s,
        "labels1": lab1s,
        "track_ids": [torch.from_numpy(x) for x in track_ids],
    }


def save_atomic(data: dict, path) -> object:
    """``torch.save`` of tensors and plain containers (label caches, checkpoints, weights)
    through ``io.atomic_write``: a failure leaves no half-written file."""
    buffer = io.BytesIO()
    torch.save(data, buffer)
    return atomic_write(path, buffer.getvalue())


def feature_record(f: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The tensors of an ``io.read_features`` dict that a label cache keeps."""
    keys = ("keypoints", "descriptors", "image_size", "scores")
    return {k: torch.from_numpy(np.asarray(f[k])) for k in keys}


def pinhole_camera(K: np.ndarray, size: np.ndarray) -> pycolmap.Camera:
    """The PINHOLE camera of intrinsics K (3, 3) and image size (w, h)."""
    return pycolmap.Camera(
        model="PINHOLE",
        width=int(size[0]),
        height=int(size[1]),
        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
    )


def camera_record(camera: pycolmap.Camera) -> dict:
    """A camera as plain values (model name, width, height, params) for a label cache."""
    return {
        "model": camera.model.name,
        "width": int(camera.width),
        "height": int(camera.height),
        "params": torch.tensor(np.asarray(camera.params, np.float64)),
    }


def scene_cameras(scene: dict) -> list[pycolmap.Camera]:
    """Per image the pycolmap camera of a 3D scene record (``cameras``, or ``K`` shared)."""
    if "cameras" in scene:
        return [
            pycolmap.Camera(
                model=c["model"],
                width=int(c["width"]),
                height=int(c["height"]),
                params=np.asarray(c["params"], np.float64),
            )
            for c in scene["cameras"]
        ]
    K = np.asarray(scene["K"])
    return [pinhole_camera(K, np.asarray(f["image_size"])) for f in scene["features"]]


def inference_tracks(
    feats: list[dict], cameras: list[pycolmap.Camera]
) -> Callable[[list[int]], list[np.ndarray]]:
    """``source_tracks`` for :func:`label_group` built as inference builds them (connecting's
    LightGlue, verification and score threshold), with the true camera of each image."""
    from ..connecting import connect_group
    from ..matching import LightGlueMatcher

    matcher = LightGlueMatcher({}, device="cpu")
    # Groups share source pairs (a target's groups, neighbouring targets): each pair is matched
    # once. Sources come sorted, so a pair always comes in the same order and the cache is exact.
    matched: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def cached(pairs: list[tuple[dict, dict]]) -> list[tuple[np.ndarray, np.ndarray]]:
        keys = [(id(a), id(b)) for a, b in pairs]
        todo = [k for k, key in enumerate(keys) if key not in matched]
        for k, result in zip(todo, matcher([pairs[k] for k in todo]) if todo else [], strict=True):
            matched[keys[k]] = result
        return [matched[key] for key in keys]

    def source_tracks(sources: list[int]) -> list[np.ndarray]:
        members = [feats[s] for s in sources]
        return connect_group(members, cached, [cameras[s] for s in sources])[0]

    return source_tracks


__all__ = [
    "CACHE",
    "camera_record",
    "feature_record",
    "inference_tracks",
    "label_group",
    "label_vectors",
    "lookalike_groups",
    "pick_groups",
    "pinhole_camera",
    "save_atomic",
    "scene_cameras",
]
