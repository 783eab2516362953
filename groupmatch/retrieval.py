"""The overlap stage: an N x N co-visibility estimate from the local features already extracted.

1. a VLAD global descriptor per image, on a codebook learned (seeded k-means) on the collection;
2. a shortlist: the ``top_k`` most similar images of each image (all pairs for small collections);
3. a cheap geometric check of each shortlisted pair: mutual nearest neighbours (with a ratio
   test) among the ``num_check_features`` strongest features, then MAGSAC++ on the fundamental
   matrix (OpenCV's USAC on a generator seeded with ``seed``), and the relative rotation of the
   two views from it (with COLMAP's prior focal length);
4. ``O[i, j]``, an estimate of the fraction of image i that is visible in image j: the share of
   image i's features that lie in grid cells holding an inlier, damped by a confidence that grows
   with the number of inliers;
5. propagation: a pair linked through verified pairs gets at least the overlap of the first pair
   times a step per further pair, ``O ** propagation_exponent`` (a max-product closure over
   paths of up to ``propagation_hops`` + 1 pairs; 0 hops turns it off), if the rotations
   composed along the path turn by at least ``propagation_min_angle``. Views more than ~50
   degrees apart still share walls and floor that local features cannot verify: the truth
   counts them, and the flattened decay keeps them above ``min_overlap``. Views that turn less
   would have been verified if they overlapped (as along a facade or a video): propagation
   leaves them out, so it reaches no further than the check does there.

``O`` is asymmetric (as the truth it approximates), its diagonal is 1 and pairs neither checked
nor reached by propagation are 0; the estimate is deterministic for a given ``seed``. Time and
memory grow linearly in N for a fixed ``top_k``: the codebook is learned on a fixed-size sample,
the similarities are computed in row blocks, only the shortlist is checked and propagation ends
below ``propagation_floor`` and at narrow paths; the only N x N arrays are the float32 overlap,
the (float32) turn of its best paths, a mask of the verified pairs and one similarity block.
"""

from __future__ import annotations

import json
import os
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from scipy.sparse import csr_matrix

from .executor import LocalExecutor, identity
from .io import list_feature_names, read_features, write_pairs

default_conf = {
    "num_clusters": 32,  # VLAD codebook size
    "kmeans_samples": 30_000,  # descriptors sampled from the collection to learn the codebook
    "kmeans_iters": 15,
    "top_k": 20,  # neighbours of each image that are checked
    "exhaustive_below": 30,  # at most this many images: check all pairs
    "num_check_features": 1024,  # strongest features of each image used by the check
    "ratio_test": 0.8,  # on descriptor distances of the mutual nearest neighbours
    "ransac_threshold": 0.002,  # epipolar distance, as a fraction of the larger image side
    "ransac_iters": 2000,
    "min_inliers": 10,  # at most: no overlap (unrelated views reach up to 9 inliers)
    "full_inliers": 30,  # at this many inliers the estimate is fully trusted
    "grid": 8,  # cells along the larger image side for the coverage
    "propagation_hops": 16,  # extend overlaps along paths of verified pairs this many times
    "propagation_gain": 1.0,  # step of a path through a pair of overlap o: min(1, gain * o) ** exp
    "propagation_exponent": 0.5,
    "propagation_floor": 0.01,  # propagated values below are dropped
    "propagation_min_angle": 30.0,  # degrees; pairs closer than this are only verified directly
    "min_overlap": 0.1,  # pairs_from_overlap keeps pairs above this (in either direction)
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


def _cell_ids(kpts: np.ndarray, size: np.ndarray, grid: int) -> tuple[np.ndarray, int]:
    """Grid cell of each keypoint (square cells, ``grid`` along the larger side)."""
    w, h = (float(s) for s in size)
    cell = max(w, h) / grid
    nx, ny = max(1, int(np.ceil(w / cell))), max(1, int(np.ceil(h / cell)))
    cx = np.clip((kpts[:, 0] / cell).astype(np.int64), 0, nx - 1)
    cy = np.clip((kpts[:, 1] / cell).astype(np.int64), 0, ny - 1)
    return cy * nx + cx, nx * ny


def coverage(kpts: np.ndarray, inliers: np.ndarray, size: np.ndarray, grid: int) -> float:
    """Share of the keypoints (n, 2) lying in a grid cell that holds an inlier (index array)."""
    if len(kpts) == 0 or len(inliers) == 0:
        return 0.0
    cells, num_cells = _cell_ids(kpts, size, grid)
    covered = np.zeros(num_cells, bool)
    covered[cells[inliers]] = True
    return float(covered[cells].mean())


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


def _guess_calibration(size: np.ndarray) -> np.ndarray:
    """(3, 3) pinhole calibration with COLMAP's prior focal length (1.2 x the larger side)."""
    w, h = (float(s) for s in size)
    f = 1.2 * max(w, h)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])


def relative_rotation(fmat: np.ndarray, pts0: np.ndarray, pts1: np.ndarray, sizes) -> np.ndarray:
    """(3, 3) rotation from view 0 to view 1, from their fundamental matrix and inliers (M, 2)
    with guessed calibrations: coarse, but enough to tell narrow from wide. The identity where
    it fails or turns by more than 90 degrees (local features do not match views that far
    apart: such a pose is an ambiguous decomposition)."""
    k0, k1 = (_guess_calibration(s) for s in sizes)
    emat = k1.T @ fmat @ k0
    n0 = (pts0 - k0[:2, 2]) / k0[0, 0]
    n1 = (pts1 - k1[:2, 2]) / k1[0, 0]
    try:
        _, rot, _, _ = cv2.recoverPose(emat, n0, n1)
    except cv2.error:
        return np.eye(3)
    return rot if turn_angle(rot) <= 90 else np.eye(3)


def turn_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation angles (degrees) of rotation matrices (..., 3, 3)."""
    cos = (np.trace(rot, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def verify(
    matches: np.ndarray, feats0: dict, feats1: dict, conf: dict
) -> tuple[int, float, float, np.ndarray]:
    """Fundamental-matrix check of tentative matches (M, 2) -> (inliers, coverage 0, coverage 1,
    (3, 3) rotation from view 0 to view 1; see :func:`relative_rotation`)."""
    if len(matches) < max(8, conf["min_inliers"]):
        return 0, 0.0, 0.0, np.eye(3)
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
        return 0, 0.0, 0.0, np.eye(3)
    keep = mask.ravel().astype(bool)
    inl = matches[keep]
    grid = conf["grid"]
    cov0 = coverage(feats0["keypoints"], inl[:, 0], feats0["image_size"], grid)
    cov1 = coverage(feats1["keypoints"], inl[:, 1], feats1["image_size"], grid)
    sizes = (feats0["image_size"], feats1["image_size"])
    rot = relative_rotation(fmat, pts0[keep], pts1[keep], sizes) if len(inl) >= 8 else np.eye(3)
    return len(inl), cov0, cov1, rot


def check_pair(feats0: dict, feats1: dict, conf: dict) -> tuple[int, float, float, np.ndarray]:
    """Geometric check of one pair -> (number of inliers, coverage in image 0, in image 1,
    (3, 3) rotation from view 0 to view 1)."""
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
) -> list[tuple[int, float, float, np.ndarray]]:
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


def overlap_from_check(num_inliers: int, cov: float, conf: dict) -> float:
    """Co-visibility estimate in [0, 1] from the check of a pair: coverage times confidence."""
    lo, hi = conf["min_inliers"], conf["full_inliers"]
    confidence = np.clip((num_inliers - lo) / max(hi - lo, 1), 0.0, 1.0)
    return float(cov * confidence)


def candidate_pairs(descs: np.ndarray | None, n: int, conf: dict) -> list[tuple[int, int]]:
    """The pairs to check: all of them for small collections, else the retrieval shortlist."""
    if n <= conf["exhaustive_below"] or conf["top_k"] >= n - 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    return shortlist(descs, conf["top_k"], conf["block_size"])


def propagate(
    src: np.ndarray,
    dst: np.ndarray,
    weight: np.ndarray,
    n: int,
    hops: int,
    floor: float,
    gain: float = 1.0,
    exponent: float = 1.0,
    rotation: np.ndarray | None = None,
    min_angle: float = 0.0,
) -> np.ndarray:
    """Extend direct overlaps along paths of verified pairs -> (N, N) float32.

    src, dst, weight (E,): directed edges ``O[src, dst] = weight`` (both directions given). A
    path i -> j -> ... -> k gives ``O[i, k] >= O[i, j] * s(O[j, .]) * ... * s(O[., k])`` with
    the step ``s(o) = min(1, gain * o) ** exponent``: the part of i seen in j is seen in k about
    as much as j is. ``exponent`` < 1 flattens the decay: views of one room share walls and
    floor well beyond the product of their neighbours' overlaps. Each entry gets the best path
    of at most ``hops`` + 1 edges (a max-product closure, by rounds that extend only the
    entries the last round improved); values below ``floor`` are dropped, which bounds the
    entries (and the work) per image for a bounded number of verified neighbours.

    rotation (E, 3, 3): the rotation from each edge's src view to its dst view. A propagated
    entry whose best path turns by less than ``min_angle`` degrees in all (the rotations
    composed along it) is dropped: views that close would have been verified directly if they
    overlapped (local features fail at wide angles, not at narrow ones).
    """
    out = np.zeros((n, n), np.float32)
    if len(src) == 0:
        return out
    if rotation is None:
        rotation = np.broadcast_to(np.eye(3), (len(src), 3, 3))
    out_angle = np.zeros((n, n), np.float32)
    direct = np.zeros((n, n), bool)
    direct[src, dst] = weight > 0
    np.maximum.at(out, (src, dst), weight.astype(np.float32))
    order = np.argsort(src, kind="stable")
    d_dst, d_rot = dst[order], np.asarray(rotation, np.float64)[order]
    d_step = np.minimum(gain * weight[order], 1.0) ** exponent
    indptr = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=n))])
    p_src, p_dst, p_w, p_rot = src, dst, weight, np.asarray(rotation, np.float64)
    for _ in range(hops):
        deg = indptr[p_dst + 1] - indptr[p_dst]
        total = int(deg.sum())
        if total == 0:
            break
        idx = (
            np.repeat(indptr[p_dst], deg) + np.arange(total) - np.repeat(np.cumsum(deg) - deg, deg)
        )
        c_src, c_dst = np.repeat(p_src, deg), d_dst[idx]
        c_w = np.repeat(p_w, deg) * d_step[idx]
        keep = (c_src != c_dst) & (c_w >= floor) & (c_w > out[c_src, c_dst])
        if not keep.any():
            break
        key = c_src[keep].astype(np.int64) * n + c_dst[keep]
        c_w = c_w[keep]
        # the best candidate of each improved entry, once each, seeds the next round
        best = np.lexsort((-c_w, key))
        first = np.concatenate([[True], key[best][1:] != key[best][:-1]])
        pick = np.flatnonzero(keep)[best[first]]  # into the candidates of this round
        key, p_w = key[best[first]], c_w[best[first]]
        from_entry = np.repeat(np.arange(len(p_rot)), deg)[pick]
        p_rot = d_rot[idx[pick]] @ p_rot[from_entry]
        p_src, p_dst = key // n, key % n
        out[p_src, p_dst] = p_w
        out_angle[p_src, p_dst] = turn_angle(p_rot)
    out[~direct & (out_angle < min_angle)] = 0
    return out


def estimate_overlap(
    features_path: Path, names: list[str], conf: dict | None = None, executor=None
) -> np.ndarray:
    """(N, N) float32 in [0, 1]: O[i, j] estimates the fraction of image i visible in image j.

    Asymmetric; the diagonal is 1. Checked pairs get the estimate of their geometric check;
    with ``propagation_hops`` > 0, pairs linked through verified pairs get at least the
    damped product along the best path (see :func:`propagate`); all others are 0. The
    geometric checks run on ``executor`` (default: this process).
    """
    conf = _conf(conf)
    features_path = Path(features_path)
    n = len(names)
    if n < 2:
        return np.eye(n, dtype=np.float32)
    exhaustive = n <= conf["exhaustive_below"] or conf["top_k"] >= n - 1
    descs = None if exhaustive else global_descriptors(features_path, names, conf)
    pairs = candidate_pairs(descs, n, conf)
    feats = [_check_features(features_path, name, conf["num_check_features"]) for name in names]
    src, dst, weight, rotation = [], [], [], []
    for (i, j), (num, cov_i, cov_j, rot) in zip(
        pairs, check_pairs(feats, pairs, conf, executor), strict=True
    ):
        o_ij, o_ji = overlap_from_check(num, cov_i, conf), overlap_from_check(num, cov_j, conf)
        if o_ij > 0 or o_ji > 0:
            src += [i, j]
            dst += [j, i]
            weight += [o_ij, o_ji]
            rotation += [rot, rot.T]
    src, dst = np.asarray(src, np.int64), np.asarray(dst, np.int64)
    overlap = propagate(
        src,
        dst,
        np.asarray(weight, np.float64),
        n,
        conf["propagation_hops"],
        conf["propagation_floor"],
        conf["propagation_gain"],
        conf["propagation_exponent"],
        np.asarray(rotation, np.float64).reshape(-1, 3, 3),
        conf["propagation_min_angle"],
    )
    np.fill_diagonal(overlap, 1.0)
    return overlap


def pairs_from_overlap(
    overlap: np.ndarray, names: list[str], min_overlap: float = default_conf["min_overlap"]
) -> list[tuple[str, str]]:
    """(name_i, name_j), i < j in row order, where max(O[i, j], O[j, i]) >= min_overlap."""
    if overlap.shape != (len(names), len(names)):
        raise ValueError(f"overlap {overlap.shape} does not match {len(names)} names")
    sym = np.maximum(overlap, overlap.T)
    return [(names[i], names[j]) for i, j in np.argwhere(np.triu(sym >= min_overlap, k=1))]


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    """All pairs (name_i, name_j), i < j."""
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def _stamp(features_path: Path, names: list[str], conf: dict) -> dict:
    """What the outputs are computed from (the features file by size and mtime_ns), as JSON."""
    stat = features_path.stat()
    stamp = {
        "features": {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns},
        "names": names,
        "conf": conf,
    }
    return json.loads(
        json.dumps(stamp, default=lambda x: x.item() if hasattr(x, "item") else str(x))
    )


def _outputs_current(paths: dict[str, Path], stamp: dict) -> bool:
    if not all(p.is_file() for p in paths.values()):
        return False
    try:
        if json.loads(paths["stamp"].read_text()) != stamp:
            return False
        shape = np.load(paths["overlap"], mmap_mode="r").shape
    except (ValueError, OSError):
        return False
    n = len(stamp["names"])
    return shape == (n, n) and paths["images"].read_text().splitlines() == stamp["names"]


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run(
    features_path: Path,
    out_dir: Path,
    conf: dict | None = None,
    overwrite: bool = False,
    executor=None,
) -> dict[str, Path]:
    """Estimate the overlap of all images in ``features_path`` and write it to ``out_dir``.

    Writes ``overlap.npy`` (N, N) float32, ``images.txt`` (its row order), ``pairs.txt`` (the
    pairs to match, hloc format) and ``overlap.json`` (what they were computed from: the
    features file's size and mtime_ns, the image names, the conf). Skips the work when all four
    exist and the stamp matches, unless ``overwrite``.
    """
    conf = _conf(conf)
    features_path, out_dir = Path(features_path), Path(out_dir)
    paths = {
        "overlap": out_dir / "overlap.npy",
        "images": out_dir / "images.txt",
        "pairs": out_dir / "pairs.txt",
        "stamp": out_dir / "overlap.json",
    }
    names = list_feature_names(features_path)
    if not names:
        raise ValueError(f"no features in {features_path}")
    stamp = _stamp(features_path, names, conf)
    if not overwrite and _outputs_current(paths, stamp):
        return paths
    out_dir.mkdir(parents=True, exist_ok=True)
    paths["stamp"].unlink(missing_ok=True)  # written last: a run cut short is redone
    overlap = estimate_overlap(features_path, names, conf, executor)
    tmp = paths["overlap"].with_name("overlap.tmp.npy")
    np.save(tmp, overlap)
    os.replace(tmp, paths["overlap"])
    _write_text(paths["images"], "".join(f"{n}\n" for n in names))
    write_pairs(paths["pairs"], pairs_from_overlap(overlap, names, conf["min_overlap"]))
    _write_text(paths["stamp"], json.dumps(stamp, indent=1))
    return paths
