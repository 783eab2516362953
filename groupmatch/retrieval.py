"""The overlap stage: an N x N co-visibility estimate from the local features already extracted.

1. a VLAD global descriptor per image, on a codebook learned (seeded k-means) on the collection;
2. a shortlist: the ``top_k`` most similar images of each image (all pairs for small collections);
3. a cheap geometric check of each shortlisted pair: mutual nearest neighbours among the
   ``num_check_features`` strongest features, then RANSAC on the fundamental matrix;
4. ``O[i, j]``, an estimate of the fraction of image i that is visible in image j: the share of
   image i's features that lie in grid cells holding an inlier, damped by a confidence that grows
   with the number of inliers;
5. propagation: a pair linked through verified pairs gets at least the (damped) product of the
   overlaps along the path (``propagation_hops``; 0 turns it off). Wide-baseline pairs that
   local features cannot verify still see much of the same structure: the truth counts them.

``O`` is asymmetric (as the truth it approximates), its diagonal is 1 and pairs neither checked
nor reached by propagation are 0. Time and memory grow linearly in N for a fixed ``top_k``: the
codebook is learned on a fixed-size sample, the similarities are computed in row blocks and only
the shortlist is checked; the only N x N arrays are the float32 overlap and one similarity block.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .io import list_feature_names, read_features, write_pairs

default_conf = {
    "num_clusters": 32,  # VLAD codebook size
    "kmeans_samples": 30_000,  # descriptors sampled from the collection to learn the codebook
    "kmeans_iters": 15,
    "top_k": 20,  # neighbours of each image that are checked
    "exhaustive_below": 30,  # at most this many images: check all pairs
    "num_check_features": 1024,  # strongest features of each image used by the check
    "ratio_test": 0.9,  # on descriptor distances of the mutual nearest neighbours
    "ransac_threshold": 0.002,  # epipolar distance, as a fraction of the larger image side
    "ransac_iters": 2000,
    "min_inliers": 12,  # at most: no overlap (unrelated views reach 9-14 inliers under F)
    "full_inliers": 30,  # at this many inliers the estimate is fully trusted
    "grid": 8,  # cells along the larger image side for the coverage
    "propagation_hops": 2,  # extend overlaps along paths of verified pairs this many times
    "propagation_gain": 1.5,
    "propagation_floor": 0.02,  # propagated values below are dropped
    "min_overlap": 0.05,  # pairs_from_overlap keeps pairs above this (in either direction)
    "block_size": 1024,  # rows of the similarity matrix computed at once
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


def _one_hot(assign: np.ndarray, k: int) -> np.ndarray:
    out = np.zeros((len(assign), k), np.float32)
    out[np.arange(len(assign)), assign] = 1
    return out


def kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> np.ndarray:
    """Seeded k-means (k-means++ init, Lloyd steps) of x (n, D) -> centres (k, D)."""
    rng = np.random.default_rng(seed)
    n = len(x)
    if n == 0:
        raise ValueError("k-means needs at least one sample")
    k = min(k, n)
    centres = [x[rng.integers(n)]]
    d2 = _sq_dists(x, centres[0][None])[:, 0]
    for _ in range(1, k):
        total = d2.sum()
        idx = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
        centres.append(x[idx])
        d2 = np.minimum(d2, _sq_dists(x, x[idx][None])[:, 0])
    c = np.stack(centres).astype(np.float32)
    for _ in range(iters):
        d = _sq_dists(x, c)
        assign = d.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = _one_hot(assign, k).T @ x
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
    res = _one_hot(assign, k).T @ desc - np.bincount(assign, minlength=k)[:, None] * centres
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


def mutual_nn(desc0: np.ndarray, desc1: np.ndarray, ratio: float = 1.0) -> np.ndarray:
    """(M, 2) indices of mutual nearest neighbours of unit descriptors (n0, D), (n1, D).

    ``ratio < 1`` also asks the nearest to be that much closer than the second nearest (in
    both directions).
    """
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros((0, 2), np.int64)
    sim = desc0 @ desc1.T
    nn01, nn10 = sim.argmax(1), (desc1 @ desc0.T).argmax(1)  # row-wise argmax is much faster
    idx0 = np.flatnonzero(nn10[nn01] == np.arange(len(desc0)))
    idx1 = nn01[idx0]
    if ratio < 1 and min(sim.shape) > 1:
        # unit vectors: squared distance = 2 - 2 * similarity; second-best only for the mutual ones
        best = sim[idx0, idx1]
        second0 = np.partition(sim[idx0], -2, axis=1)[:, -2]
        second1 = np.partition(sim[:, idx1], -2, axis=0)[-2]
        d2, r2 = 2 - 2 * best, ratio**2
        ok = (d2 <= r2 * (2 - 2 * second0)) & (d2 <= r2 * (2 - 2 * second1))
        idx0, idx1 = idx0[ok], idx1[ok]
    return np.stack([idx0, idx1], -1).astype(np.int64)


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


def check_pair(feats0: dict, feats1: dict, conf: dict) -> tuple[int, float, float]:
    """Geometric check of one pair -> (number of inliers, coverage in image 0, in image 1)."""
    conf = _conf(conf)
    matches = mutual_nn(feats0["descriptors"], feats1["descriptors"], conf["ratio_test"])
    if len(matches) < max(8, conf["min_inliers"]):
        return 0, 0.0, 0.0
    pts0 = feats0["keypoints"][matches[:, 0]].astype(np.float64)
    pts1 = feats1["keypoints"][matches[:, 1]].astype(np.float64)
    side = float(max(feats0["image_size"].max(), feats1["image_size"].max()))
    cv2.setRNGSeed(conf["seed"])  # FM_RANSAC draws from OpenCV's global RNG
    _, mask = cv2.findFundamentalMat(
        pts0, pts1, cv2.FM_RANSAC, conf["ransac_threshold"] * side, 0.999, conf["ransac_iters"]
    )
    if mask is None:
        return 0, 0.0, 0.0
    inl = matches[mask.ravel().astype(bool)]
    grid = conf["grid"]
    cov0 = coverage(feats0["keypoints"], inl[:, 0], feats0["image_size"], grid)
    cov1 = coverage(feats1["keypoints"], inl[:, 1], feats1["image_size"], grid)
    return len(inl), cov0, cov1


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
) -> np.ndarray:
    """Extend direct overlaps along paths of verified pairs -> (N, N) float32.

    src, dst, weight (E,): directed edges ``O[src, dst] = weight`` (both directions given). A
    path i -> j -> k gives ``O[i, k] >= O[i, j] * min(1, gain * O[j, k])``: the part of i seen
    in j is seen in k about as much as j is (``gain`` > 1 because views that see the same
    structure from nearby overlap more than independent regions would). ``hops`` extensions;
    values below ``floor`` are dropped, which keeps the number of entries (and the work) linear
    in N for a bounded number of verified neighbours per image.
    """
    out = np.zeros((n, n), np.float32)
    np.maximum.at(out, (src, dst), weight.astype(np.float32))
    order = np.argsort(src, kind="stable")
    d_dst, d_w = dst[order], weight[order]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=n))])
    p_src, p_dst, p_w = src, dst, weight
    for _ in range(hops):
        deg = indptr[p_dst + 1] - indptr[p_dst]
        total = int(deg.sum())
        if total == 0:
            break
        starts = np.repeat(indptr[p_dst], deg)
        idx = starts + np.arange(total) - np.repeat(np.cumsum(deg) - deg, deg)
        c_src, c_dst = np.repeat(p_src, deg), d_dst[idx]
        c_w = np.repeat(p_w, deg) * np.minimum(gain * d_w[idx], 1.0)
        keep = (c_src != c_dst) & (c_w >= floor) & (c_w > out[c_src, c_dst])
        c_src, c_dst, c_w = c_src[keep], c_dst[keep], c_w[keep]
        np.maximum.at(out, (c_src, c_dst), c_w.astype(np.float32))
        # the improved entries, once each, seed the next extension
        key = np.unique(c_src.astype(np.int64) * n + c_dst)
        p_src, p_dst = key // n, key % n
        p_w = out[p_src, p_dst].astype(np.float64)
    return out


def estimate_overlap(features_path: Path, names: list[str], conf: dict | None = None) -> np.ndarray:
    """(N, N) float32 in [0, 1]: O[i, j] estimates the fraction of image i visible in image j.

    Asymmetric; the diagonal is 1. Checked pairs get the estimate of their geometric check;
    with ``propagation_hops`` > 0, pairs linked through verified pairs get at least the
    product along the path (see :func:`propagate`); all others are 0.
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
    src, dst, weight = [], [], []
    for i, j in pairs:
        num, cov_i, cov_j = check_pair(feats[i], feats[j], conf)
        o_ij, o_ji = overlap_from_check(num, cov_i, conf), overlap_from_check(num, cov_j, conf)
        if o_ij > 0 or o_ji > 0:
            src += [i, j]
            dst += [j, i]
            weight += [o_ij, o_ji]
    src, dst = np.asarray(src, np.int64), np.asarray(dst, np.int64)
    overlap = propagate(
        src,
        dst,
        np.asarray(weight, np.float64),
        n,
        conf["propagation_hops"],
        conf["propagation_floor"],
        conf["propagation_gain"],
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


def _outputs_current(paths: dict[str, Path], features_path: Path, names: list[str]) -> bool:
    if not all(p.is_file() for p in paths.values()):
        return False
    if min(p.stat().st_mtime for p in paths.values()) < features_path.stat().st_mtime:
        return False
    if paths["images"].read_text().splitlines() != names:
        return False
    try:
        shape = np.load(paths["overlap"], mmap_mode="r").shape
    except (ValueError, OSError):
        return False
    return shape == (len(names), len(names))


def run(
    features_path: Path, out_dir: Path, conf: dict | None = None, overwrite: bool = False
) -> dict[str, Path]:
    """Estimate the overlap of all images in ``features_path`` and write it to ``out_dir``.

    Writes ``overlap.npy`` (N, N) float32, ``images.txt`` (its row order) and ``pairs.txt`` (the
    pairs to match, hloc format). Skips the work when all three are newer than the features and
    list the same images, unless ``overwrite``.
    """
    conf = _conf(conf)
    features_path, out_dir = Path(features_path), Path(out_dir)
    paths = {
        "overlap": out_dir / "overlap.npy",
        "images": out_dir / "images.txt",
        "pairs": out_dir / "pairs.txt",
    }
    names = list_feature_names(features_path)
    if not names:
        raise ValueError(f"no features in {features_path}")
    if not overwrite and _outputs_current(paths, features_path, names):
        return paths
    out_dir.mkdir(parents=True, exist_ok=True)
    overlap = estimate_overlap(features_path, names, conf)
    tmp = paths["overlap"].with_name("overlap.tmp.npy")
    np.save(tmp, overlap)
    os.replace(tmp, paths["overlap"])
    tmp = paths["images"].with_name("images.txt.tmp")
    tmp.write_text("".join(f"{n}\n" for n in names))
    os.replace(tmp, paths["images"])
    write_pairs(paths["pairs"], pairs_from_overlap(overlap, names, conf["min_overlap"]))
    return paths
