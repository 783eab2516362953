"""The overlap stage: which pairs to match, and an N x N co-visibility estimate for grouping.

1. a VLAD global descriptor per image, on a codebook learned (seeded k-means) on the collection;
2. the candidate pairs: all of them up to ``exhaustive_below`` images, else each image with its
   ``top_k`` most similar images; for the frames of a video (``sequential_window``), each frame
   with its next frames and its most similar frames further away (loop closures);
3. a cheap geometric check of each candidate: mutual nearest neighbours (with a ratio test)
   among the ``num_check_features`` strongest features, then MAGSAC++ on the fundamental matrix
   (OpenCV's USAC on a generator seeded with ``seed``);
4. tracks: the inliers of every pair with at least ``min_inliers`` of them, joined across the
   collection by union-find (``tracks.build_tracks``, as connecting joins a group's matches);
5. ``O[i, j] = |T_i & T_j| / min(|T_i|, |T_j|)`` with T_i the tracks seen in image i
   (``tracks.track_covisibility``): the overlap of MegaDepth / D2-Net, computed from a sparse
   reconstruction the same way, on whose scale CoMatcher's grouping thresholds are set. A
   track reaches through third views, as a reconstruction's points do; with
   ``third_views=False`` only the checked and verified pairs get a value.

The pairs to match (``pairs.txt``) are every candidate, whatever its check said (the check is
for grouping; a pair it misses may still be matched and verified by the matcher), plus the
pairs outside the shortlist that share tracks (``O >= min_overlap``; not for video frames), plus,
with a shortlist, the pairs that share fewer tracks (``0 < O < min_overlap``, each image's
``expand`` strongest) and pass the same check.

``O`` is symmetric, its diagonal is 1, and it is deterministic for a given ``seed``. Time and
memory grow linearly in N for a fixed ``top_k``: the codebook is learned on a fixed-size sample,
the similarities are computed in row blocks, only the candidates are checked; the only N x N
arrays are the float32 overlap and the shared-track counts.
"""

from __future__ import annotations

import json
import os
import re
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from scipy.sparse import csr_matrix

from .executor import LocalExecutor, identity
from .io import atomic_write, features_digest, list_feature_names, read_features, write_pairs
from .text import plural
from .tracks import build_tracks, track_covisibility

default_conf = {
    "num_clusters": 32,  # VLAD codebook size
    "kmeans_samples": 30_000,  # descriptors sampled from the collection to learn the codebook
    "kmeans_iters": 15,
    "top_k": 20,  # neighbours of each image that are matched
    "exhaustive_below": 30,  # at most this many images: match all pairs
    "num_check_features": 2048,  # strongest features of each image used by the check
    "ratio_test": 0.9,  # on descriptor distances of the mutual nearest neighbours
    "ransac_threshold": 0.002,  # epipolar distance, as a fraction of the larger image side
    "ransac_iters": 2000,
    "min_inliers": 10,  # fewer: the pair adds no tracks (unrelated views reach up to 9)
    "third_views": True,  # count tracks shared through third views, as a reconstruction does
    "min_overlap": 0.1,  # pairs beyond the candidates are matched from this overlap up
    # with a shortlist: each image's pairs that share tracks but stay under min_overlap, up to
    # this many, are checked too; those that pass are matched
    "expand": 20,
    # frames of a video: each with its next ``sequential_window`` frames (name order) and its
    # ``loop_candidates`` most similar frames beyond them, instead of the shortlist
    "sequential_window": None,
    "loop_candidates": 5,
    "block_size": 1024,  # rows of the similarity matrix computed at once
    "check_batch": 16,  # images whose check similarities to one image are computed at once
    "seed": 0,
}


def _conf(conf: dict | None) -> dict:
    conf = {**default_conf, **(conf or {})}
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ValueError(f"unknown retrieval options: {sorted(unknown)}")
    return conf


def _normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def _read_descriptors(features_path: Path, name: str) -> np.ndarray:
    """(n, D) L2-normalised float32 descriptors of one image."""
    return _normalize(read_features(features_path, name)["descriptors"].astype(np.float32))


def _sq_dists(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(n, K) squared distances between the rows of x (n, D) and c (K, D)."""
    return np.maximum((x * x).sum(1)[:, None] - 2 * x @ c.T + (c * c).sum(1)[None], 0)


def _cluster_sums(x: np.ndarray, assign: np.ndarray, k: int) -> np.ndarray:
    """(k, D) sums of the rows of x (n, D) per cluster: a sparse product (a dense one-hot
    product or ``np.add.at`` are ~50x slower)."""
    n = len(assign)
    one_hot = csr_matrix((np.ones(n, x.dtype), (assign, np.arange(n))), shape=(k, n))
    return np.asarray(one_hot @ x)


def kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """Seeded k-means (k-means++ init, Lloyd steps) of x (n, D) -> centres (k, D)."""
    rng = np.random.default_rng(seed)
    n = len(x)
    if n == 0:
        raise ValueError("k-means needs at least one sample")
    k = min(k, n)
    xx = (x * x).sum(1)
    centres = [x[rng.integers(n)]]
    d2 = np.maximum(xx - 2 * x @ centres[0] + centres[0] @ centres[0], 0)
    for _ in range(1, k):
        total = d2.sum()
        idx = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres.append(x[idx])
        d2 = np.minimum(d2, np.maximum(xx - 2 * x @ x[idx] + xx[idx], 0))
    c = np.stack(centres).astype(np.float32)
    for _ in range(iters):
        d = _sq_dists(x, c)
        assign = d.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = _cluster_sums(x, assign, k)
        empty = counts == 0
        c_new = sums / np.maximum(counts, 1)[:, None]
        if empty.any():  # re-seed empty clusters at the worst-fitted samples
            worst = np.argsort(-d[np.arange(n), assign], kind="stable")[: empty.sum()]
            c_new[empty] = x[worst]
        if np.allclose(c_new, c):
            break
        c = c_new.astype(np.float32)
    return c


def vlad(desc: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD of desc (n, D) on centres (K, D) -> (K * D,), power-, intra- and L2-normalised."""
    k, dim = centres.shape
    if len(desc) == 0:
        return np.zeros(k * dim, np.float32)
    assign = _sq_dists(desc, centres).argmin(1)
    res = _cluster_sums(desc, assign, k) - np.bincount(assign, minlength=k)[:, None] * centres
    res = np.sign(res) * np.sqrt(np.abs(res))
    return _normalize(_normalize(res).reshape(-1)).astype(np.float32)


def global_descriptors(
    features_path: Path, names: list[str], conf: dict | None = None
) -> np.ndarray:
    """(N, K * D) L2-normalised VLAD descriptors of the images ``names``, in that order."""
    conf = _conf(conf)
    features_path = Path(features_path)
    rng = np.random.default_rng(conf["seed"])
    quota = max(1, -(-conf["kmeans_samples"] // max(len(names), 1)))
    sample = []
    for name in names:
        desc = _read_descriptors(features_path, name)
        if len(desc) > quota:
            desc = desc[np.sort(rng.choice(len(desc), quota, replace=False))]
        sample.append(desc)
    centres = kmeans(
        np.concatenate(sample), conf["num_clusters"], conf["kmeans_iters"], conf["seed"]
    )
    return np.stack([vlad(_read_descriptors(features_path, n), centres) for n in names])


def shortlist(descs: np.ndarray, top_k: int, block_size: int = 1024) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, sorted, where j is among the ``top_k`` nearest of i or i of j.

    descs: (N, D) L2-normalised global descriptors; similarity is their dot product, ties go to
    the lower index. ``top_k >= N - 1`` gives all pairs.
    """
    n = len(descs)
    if top_k >= n - 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    if top_k <= 0:
        return []
    pairs = set()
    for start in range(0, n, block_size):
        sim = descs[start : start + block_size] @ descs.T
        rows = np.arange(len(sim))
        sim[rows, rows + start] = -np.inf
        order = np.argsort(-sim, axis=1, kind="stable")[:, :top_k]
        for r, nbrs in enumerate(order):
            i = r + start
            pairs.update((min(i, j), max(i, j)) for j in nbrs.tolist())
    return sorted(pairs)


def frame_order(names: list[str]) -> list[int]:
    """Indices of ``names`` in the order of their frames: numbers compared as numbers, so
    ``frame_9`` comes before ``frame_10``."""

    def key(k: int):
        parts = re.split(r"(\d+)", names[k])
        return [(0, int(p), "") if p.isdigit() else (1, 0, p) for p in parts], names[k]

    return sorted(range(len(names)), key=key)


def sequential_pairs(
    n: int,
    window: int,
    descs: np.ndarray | None = None,
    num_loop: int = 0,
    block_size: int = 1024,
) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, sorted, of ``n`` frames in order: each frame with its next
    ``window`` frames, and (with ``descs``, (N, D) L2-normalised global descriptors of the
    frames in that order) with its ``num_loop`` most similar frames more than ``window``
    frames away: the loop closures of a path that comes back, as COLMAP's sequential matcher
    finds them with its vocabulary tree."""
    if window < 1:
        raise ValueError(f"the window must be at least 1 frame, got {window}")
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + window + 1))}
    if descs is not None and num_loop > 0:
        if len(descs) != n:
            raise ValueError(f"{len(descs)} descriptors for {n} frames")
        for start in range(0, n, block_size):
            sim = descs[start : start + block_size] @ descs.T
            rows = np.arange(start, start + len(sim))
            near = np.abs(rows[:, None] - np.arange(n)[None]) <= window
            sim[near] = -np.inf
            order = np.argsort(-sim, axis=1, kind="stable")[:, :num_loop]
            for r, nbrs in enumerate(order):
                i = int(rows[r])
                pairs.update((min(i, j), max(i, j)) for j in nbrs.tolist() if not near[r, j])
    return sorted(pairs)


def _check_features(features_path: Path, name: str, num: int) -> dict[str, np.ndarray]:
    """The ``num`` highest-scoring features of an image, descriptors L2-normalised."""
    feats = read_features(features_path, name)
    keep = np.argsort(-feats["scores"], kind="stable")[:num]
    return {
        "keypoints": feats["keypoints"][keep].astype(np.float32),
        "descriptors": _normalize(feats["descriptors"][keep].astype(np.float32)),
        "image_size": np.asarray(feats["image_size"]).astype(np.int64),
    }


def _mutual_from_sim(sim: np.ndarray, ratio: float = 1.0) -> np.ndarray:
    """(M, 2) mutual nearest neighbours from a similarity block (n0, n1) of unit descriptors."""
    if sim.size == 0:
        return np.zeros((0, 2), np.int64)
    nn01 = sim.argmax(1)
    # the column maxima are fast where a column-wise argmax is not: i is the nearest of its
    # nearest j if it reaches j's maximum (the first such i on ties, as an argmax would)
    best = sim[np.arange(len(sim)), nn01]
    idx0 = np.flatnonzero(best >= sim.max(0)[nn01])
    idx1, first = np.unique(nn01[idx0], return_index=True)
    idx0 = idx0[first]
    order = np.argsort(idx0, kind="stable")
    idx0, idx1 = idx0[order], idx1[order]
    if ratio < 1 and min(sim.shape) > 1:
        # unit vectors: squared distance = 2 - 2 * similarity; second-best only for the mutual ones
        best = sim[idx0, idx1]
        rows, cols = sim[idx0], sim[:, idx1]  # copies: mask the best, the maximum is the second
        rows[np.arange(len(idx0)), idx1] = -np.inf
        cols[idx0, np.arange(len(idx0))] = -np.inf
        second0, second1 = rows.max(1), cols.max(0)
        d2, r2 = 2 - 2 * best, ratio**2
        ok = (d2 <= r2 * (2 - 2 * second0)) & (d2 <= r2 * (2 - 2 * second1))
        idx0, idx1 = idx0[ok], idx1[ok]
    return np.stack([idx0, idx1], -1).astype(np.int64)


def mutual_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 1.0) -> np.ndarray:
    """(M, 2) indices of mutual nearest neighbours of unit descriptors (n0, D), (n1, D).

    ``ratio < 1`` also asks the nearest to be that much closer than the second nearest (in
    both directions).
    """
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros((0, 2), np.int64)
    return _mutual_from_sim(desc0 @ desc1.T, ratio)


def _usac_params(conf: dict, threshold: float) -> cv2.UsacParams:
    """MAGSAC++ on the fundamental matrix, on its own seeded generator (deterministic)."""
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.loIterations = 10
    params.loSampleSize = 14
    params.final_polisher = cv2.MAGSAC
    params.final_polisher_iterations = 10
    params.neighborsSearch = cv2.NEIGH_GRID
    params.isParallel = False
    params.threshold = threshold
    params.confidence = 0.999
    params.maxIterations = conf["ransac_iters"]
    params.randomGeneratorState = conf["seed"]
    return params


def verify(matches: np.ndarray, feats0: dict, feats1: dict, conf: dict) -> np.ndarray:
    """Fundamental-matrix check of tentative matches (M, 2) -> their inliers (K, 2)."""
    none = np.zeros((0, 2), np.int64)
    if len(matches) < max(8, conf["min_inliers"]):
        return none
    pts0 = feats0["keypoints"][matches[:, 0]].astype(np.float64)
    pts1 = feats1["keypoints"][matches[:, 1]].astype(np.float64)
    side = float(max(feats0["image_size"].max(), feats1["image_size"].max()))
    try:
        fmat, mask = cv2.findFundamentalMat(
            pts0, pts1, _usac_params(conf, conf["ransac_threshold"] * side)
        )
    except cv2.error:  # USAC asserts on some degenerate samples instead of returning nothing
        fmat, mask = None, None
    if mask is None or fmat is None or fmat.shape != (3, 3):
        return none
    return matches[mask.ravel().astype(bool)]


def check_pair(feats0: dict, feats1: dict, conf: dict) -> np.ndarray:
    """Geometric check of one pair -> its inlier matches (K, 2), indices into each image's
    check features."""
    conf = _conf(conf)
    matches = mutual_nn(feats0["descriptors"], feats1["descriptors"], conf["ratio_test"])
    return verify(matches, feats0, feats1, conf)


def _check_batch(feats_and_conf: tuple[list[dict], dict], item: tuple[int, list[int]]) -> list:
    """The checks of image i against the images of one batch, with one similarity product."""
    feats, conf = feats_and_conf
    i, batch = item
    sim = feats[i]["descriptors"] @ np.concatenate([feats[j]["descriptors"] for j in batch]).T
    bounds = np.cumsum([0] + [len(feats[j]["descriptors"]) for j in batch])
    return [
        verify(_mutual_from_sim(sim[:, lo:hi], conf["ratio_test"]), feats[i], feats[j], conf)
        for j, lo, hi in zip(batch, bounds[:-1], bounds[1:], strict=True)
    ]


def check_pairs(
    feats: list[dict], pairs: list[tuple[int, int]], conf: dict, executor=None
) -> list[np.ndarray]:
    """:func:`check_pair` of each pair (i, j), with the similarities of image i to up to
    ``check_batch`` images j in one product (small products are dominated by overhead); the
    batches run on ``executor`` (default: this process)."""
    conf = _conf(conf)
    by_first: dict[int, list[int]] = {}
    for i, j in pairs:
        by_first.setdefault(i, []).append(j)
    step = conf["check_batch"]
    items = [
        (i, nbrs[s : s + step]) for i, nbrs in by_first.items() for s in range(0, len(nbrs), step)
    ]
    executor = executor or LocalExecutor()
    results = {}
    checks = executor.map(_check_batch, items, setup=partial(identity, (feats, conf)))
    for (i, batch), batch_results in zip(items, checks, strict=True):
        results.update({(i, j): r for j, r in zip(batch, batch_results, strict=True)})
    return [results[p] for p in pairs]


def candidate_pairs(features_path: Path, names: list[str], conf: dict) -> list[tuple[int, int]]:
    """The pairs to check and match: all of them up to ``exhaustive_below`` images, else the
    retrieval shortlist of the VLAD descriptors; frames of a video (``sequential_window``):
    :func:`sequential_pairs` in :func:`frame_order`, whatever their number."""
    conf = _conf(conf)
    n = len(names)
    if conf["sequential_window"] is not None:
        order = frame_order(names)
        descs = None
        if conf["loop_candidates"] > 0 and n > conf["sequential_window"] + 1:
            descs = global_descriptors(features_path, [names[k] for k in order], conf)
        seq = sequential_pairs(n, conf["sequential_window"], descs, conf["loop_candidates"])
        return sorted({tuple(sorted((order[a], order[b]))) for a, b in seq})
    if n <= conf["exhaustive_below"] or conf["top_k"] >= n - 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    descs = global_descriptors(features_path, names, conf)
    return shortlist(descs, conf["top_k"], conf["block_size"])


def check_tracks(
    feats: list[dict], pairs: list[tuple[int, int]], conf: dict, executor=None
) -> tuple[list[np.ndarray], list[tuple[int, int]]]:
    """Tracks of the check features (per image (n_i,) int64, -1 for none) from the inliers of
    the pairs that pass the check, and those pairs."""
    verified = verified_pairs(feats, pairs, conf, executor)
    track_ids = build_tracks([len(f["keypoints"]) for f in feats], verified)
    return track_ids, sorted(verified)


def verified_pairs(
    feats: list[dict], pairs: list[tuple[int, int]], conf: dict, executor=None
) -> dict[tuple[int, int], np.ndarray]:
    """The pairs that pass the check (``min_inliers`` inliers or more), with their inliers."""
    conf = _conf(conf)
    checks = check_pairs(feats, pairs, conf, executor)
    return {p: m for p, m in zip(pairs, checks, strict=True) if len(m) >= conf["min_inliers"]}


def expansion_pairs(
    overlap: np.ndarray,
    candidates: list[tuple[int, int]],
    min_overlap: float,
    per_image: int,
) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, sorted, outside ``candidates`` that share tracks (``overlap`` > 0)
    but less than ``min_overlap``: each image's ``per_image`` with the largest overlap (ties to
    the lower index), so that checking them costs at most N x ``per_image`` checks."""
    n = len(overlap)
    sym = np.maximum(overlap, overlap.T).astype(np.float64)
    open_ = (sym > 0) & (sym < min_overlap)
    np.fill_diagonal(open_, False)
    for i, j in candidates:
        open_[i, j] = open_[j, i] = False
    pairs = set()
    for i in range(n):
        cols = np.flatnonzero(open_[i])
        if len(cols):
            best = cols[np.lexsort((cols, -sym[i, cols]))[:per_image]]
            pairs.update((min(i, int(j)), max(i, int(j))) for j in best)
    return sorted(pairs)


def overlap_and_pairs(
    features_path: Path,
    names: list[str],
    conf: dict | None = None,
    executor=None,
    candidates: list[tuple[int, int]] | None = None,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """:func:`estimate_overlap` and the pairs beyond the candidates that it verified: with a
    shortlist (not every pair a candidate, not video frames), the pairs that share tracks but
    stay under ``min_overlap`` (:func:`expansion_pairs`, up to ``expand`` per image) are
    checked too, and those that pass join the tracks and the pairs to match."""
    conf = _conf(conf)
    features_path = Path(features_path)
    n = len(names)
    if n < 2:
        return np.eye(n, dtype=np.float32), []
    if candidates is None:
        candidates = candidate_pairs(features_path, names, conf)
    feats = [_check_features(features_path, name, conf["num_check_features"]) for name in names]
    verified = verified_pairs(feats, candidates, conf, executor)
    track_ids = build_tracks([len(f["keypoints"]) for f in feats], verified)
    overlap = track_covisibility(track_ids)
    added: list[tuple[int, int]] = []
    every = len(candidates) >= n * (n - 1) // 2
    if conf["expand"] > 0 and not every and conf["sequential_window"] is None:
        extra = expansion_pairs(overlap, candidates, conf["min_overlap"], conf["expand"])
        found = verified_pairs(feats, extra, conf, executor)
        if found:
            verified.update(found)
            added = sorted(found)
            track_ids = build_tracks([len(f["keypoints"]) for f in feats], verified)
            overlap = track_covisibility(track_ids)
    if not conf["third_views"]:
        keep = np.eye(n, dtype=bool)
        for i, j in verified:
            keep[i, j] = keep[j, i] = True
        overlap[~keep] = 0
    return overlap, added


def estimate_overlap(
    features_path: Path,
    names: list[str],
    conf: dict | None = None,
    executor=None,
    candidates: list[tuple[int, int]] | None = None,
) -> np.ndarray:
    """(N, N) float32 in [0, 1]: the share of tracks two images have in common (see the module
    docstring). Symmetric, diagonal 1. The geometric checks (of ``candidates``, default
    :func:`candidate_pairs`, and of :func:`overlap_and_pairs`' expansion) run on ``executor``
    (default: this process)."""
    return overlap_and_pairs(features_path, names, conf, executor, candidates)[0]


def pairs_from_overlap(
    overlap: np.ndarray, names: list[str], min_overlap: float = default_conf["min_overlap"]
) -> list[tuple[str, str]]:
    """(name_i, name_j), i < j in row order, where max(O[i, j], O[j, i]) >= min_overlap."""
    if overlap.shape != (len(names), len(names)):
        raise ValueError(f"overlap {overlap.shape} does not match {len(names)} names")
    sym = np.maximum(overlap, overlap.T)
    return [(names[i], names[j]) for i, j in np.argwhere(np.triu(sym >= min_overlap, k=1))]


def pairs_to_match(
    overlap: np.ndarray,
    names: list[str],
    candidates: list[tuple[int, int]],
    min_overlap: float = default_conf["min_overlap"],
) -> list[tuple[str, str]]:
    """The candidate pairs (i, j), whatever their check said, and the pairs whose overlap
    reaches ``min_overlap`` (shared tracks through third views), each once, in row order."""
    index = {name: i for i, name in enumerate(names)}
    keys = {(min(i, j), max(i, j)) for i, j in candidates if i != j}
    keys |= {(index[a], index[b]) for a, b in pairs_from_overlap(overlap, names, min_overlap)}
    return [(names[i], names[j]) for i, j in sorted(keys)]


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    """All pairs (name_i, name_j), i < j."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def _stamp(features_path: Path, names: list[str], conf: dict) -> dict:
    """What the outputs are computed from (the features file by size and mtime_ns), as JSON.
    The written stamp adds the features' content digest (``features.sha1``)."""
    stat = features_path.stat()
    stamp = {
        "features": {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns},
        "names": names,
        "conf": conf,
    }
    return json.loads(
        json.dumps(stamp, default=lambda x: x.item() if hasattr(x, "item") else str(x))
    )


def _outputs_current(paths: dict[str, Path], stamp: dict, features_path: Path) -> bool:
    """Whether the outputs were computed from ``stamp``. Where only the features file's size or
    time differ, its content decides (then the stamp takes the new size and time)."""
    if not all(p.is_file() for p in paths.values()):
        return False
    try:
        stored = json.loads(paths["stamp"].read_text())
        shape = np.load(paths["overlap"], mmap_mode="r").shape
    except (ValueError, OSError):
        return False
    if not isinstance(stored, dict) or not isinstance(stored.get("features"), dict):
        return False
    digest = stored["features"].pop("sha1", None)
    if stored != stamp:
        others = [k for k in set(stored) | set(stamp) if k != "features"]
        if digest is None or any(stored.get(k) != stamp.get(k) for k in others):
            return False
        if features_digest(features_path, stamp["names"]) != digest:
            return False
        atomic_write(paths["stamp"], _stamp_text(stamp, digest))
    n = len(stamp["names"])
    return shape == (n, n) and paths["images"].read_text().splitlines() == stamp["names"]


def _stamp_text(stamp: dict, digest: str) -> str:
    return json.dumps({**stamp, "features": {**stamp["features"], "sha1": digest}}, indent=1)


def given_overlap(overlap_path: Path, names_path: Path | None, names: list[str]) -> np.ndarray:
    """A user's co-visibility (``.npy``, validated as ``groupmatch group --overlap`` does) in
    the row order ``names``. ``names_path`` lists its rows' image names, one a line (default:
    the order ``names``, as OUT/images.txt lists them); it must name exactly these images."""
    from .errors import GroupmatchError
    from .grouping import load_overlap, read_names, validate_overlap

    given = None if names_path is None else read_names(names_path)
    overlap = validate_overlap(load_overlap(overlap_path), given, str(overlap_path))
    if given is None:
        if len(overlap) != len(names):
            raise GroupmatchError(
                f"{overlap_path}: a {len(overlap)}x{len(overlap)} overlap matrix for "
                f"{plural(len(names), 'image')}: pass --names with its rows' image names"
            )
        given = names
    missing, extra = sorted(set(names) - set(given)), sorted(set(given) - set(names))
    if missing or extra:
        what = (
            f"lacks {missing[0]!r}" if missing else f"names {extra[0]!r}, not an image of the run"
        )
        raise GroupmatchError(
            f"{names_path}: the overlap's image names do not match the run's images ({what}): "
            "give one name per image, as OUT/images.txt lists them"
        )
    row = {name: i for i, name in enumerate(given)}
    order = [row[n] for n in names]
    out = overlap[np.ix_(order, order)].astype(np.float32)
    np.fill_diagonal(out, 1.0)
    return out


def _file_stamp(path: Path | None) -> dict | None:
    if path is None:
        return None
    stat = Path(path).stat()
    return {"path": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def run(
    features_path: Path,
    out_dir: Path,
    conf: dict | None = None,
    overwrite: bool = False,
    executor=None,
    overlap_path: Path | None = None,
    names_path: Path | None = None,
    names: list[str] | None = None,
) -> dict[str, Path]:
    """Estimate the overlap of the images ``names`` (default: all in ``features_path``) and
    write it to ``out_dir``.

    Writes ``overlap.npy`` (N, N) float32, ``images.txt`` (its row order), ``pairs.txt`` (the
    pairs to match, hloc format: :func:`pairs_to_match`) and ``overlap.json`` (what they were
    computed from: the features file's size, mtime_ns and content digest, the image names, the
    conf). Skips the work when all four exist and the stamp matches (a features file whose time
    changed but not its content matches), unless ``overwrite``. With ``overlap_path`` the
    co-visibility is the user's (:func:`given_overlap`) instead of the estimate; the pairs to
    match are then all pairs up to ``exhaustive_below`` images, else those with
    ``O >= min_overlap``.
    """
    conf = _conf(conf)
    features_path, out_dir = Path(features_path), Path(out_dir)
    paths = {
        "overlap": out_dir / "overlap.npy",
        "images": out_dir / "images.txt",
        "pairs": out_dir / "pairs.txt",
        "stamp": out_dir / "overlap.json",
    }
    stored = list_feature_names(features_path)
    names = stored if names is None else [n for n in names if n in set(stored)]
    if not names:
        raise ValueError(f"no features in {features_path}")
    given = None
    if overlap_path is not None:
        given = given_overlap(Path(overlap_path), names_path and Path(names_path), names)
    stamp = _stamp(features_path, names, conf)
    if given is not None:
        stamp["given"] = {"overlap": _file_stamp(overlap_path), "names": _file_stamp(names_path)}
    if not overwrite and _outputs_current(paths, stamp, features_path):
        return paths
    out_dir.mkdir(parents=True, exist_ok=True)
    paths["stamp"].unlink(missing_ok=True)  # written last: a run cut short is redone
    if given is None:
        candidates = candidate_pairs(features_path, names, conf)
        overlap, added = overlap_and_pairs(features_path, names, conf, executor, candidates)
        candidates = sorted(set(candidates) | set(added))
    else:
        n = len(names)
        small = n <= conf["exhaustive_below"]
        candidates = [(i, j) for i in range(n) for j in range(i + 1, n)] if small else []
        overlap = given
    tmp = paths["overlap"].with_name("overlap.tmp.npy")
    np.save(tmp, overlap)
    os.replace(tmp, paths["overlap"])
    atomic_write(paths["images"], "".join(f"{n}\n" for n in names))
    # video frames: the window and the loop closures only, as COLMAP's sequential matcher (the
    # tracks of a long shot reach far along it, and every co-visible pair would be many)
    extend = conf["min_overlap"] if conf["sequential_window"] is None else np.inf
    write_pairs(paths["pairs"], pairs_to_match(overlap, names, candidates, extend))
    digest = features_digest(features_path, names)
    atomic_write(paths["stamp"], _stamp_text(stamp, digest))
    return paths
