"""Pairwise matching: mutual nearest neighbours (the ``nn`` baseline) and the pairwise stage that
writes ``matches.h5`` for any pairwise matcher (``nn`` or ``lightglue``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .executor import LocalExecutor, identity
from .io import atomic_h5, list_pairs_in_matches, names_to_pair, read_features, write_matches

CHUNK = 64  # pairs per atomic commit of matches.h5

nn_default_conf = {"ratio_test": None, "min_similarity": None, "batch_size": 16}


def pad_stack(arrays: Sequence[np.ndarray], dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack (N_b, dim) arrays into (B, N_max, dim) zeros-padded, with a (B, N_max) bool mask."""
    n_max = max([len(a) for a in arrays] + [1])
    out = torch.zeros(len(arrays), n_max, dim)
    mask = torch.zeros(len(arrays), n_max, dtype=torch.bool)
    for b, a in enumerate(arrays):
        out[b, : len(a)] = torch.from_numpy(np.asarray(a, np.float32).reshape(-1, dim))
        mask[b, : len(a)] = True
    return out, mask


def mutual_nn(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
    ratio_test: float | None = None,
    min_similarity: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of L2-normalised descriptors, batched.

    Args:
        desc0: (B, N, D), desc1: (B, M, D); mask0 (B, N), mask1 (B, M): True for real points.
        ratio_test: Lowe's ratio on distances (nearest / second nearest must be below it).
        min_similarity: minimum cosine similarity of a match.
    Returns:
        matches0 (B, N) long, index into image 1 or -1; scores0 (B, N) cosine similarity, 0 if none.
    """
    B, N, _ = desc0.shape
    M = desc1.shape[1]
    if N == 0 or M == 0:
        return desc0.new_full((B, N), -1, dtype=torch.long), desc0.new_zeros((B, N))
    sim = desc0 @ desc1.transpose(1, 2)
    if mask0 is not None:
        sim = sim.masked_fill(~mask0[:, :, None], -2.0)
    if mask1 is not None:
        sim = sim.masked_fill(~mask1[:, None, :], -2.0)
    best0, nn0 = sim.max(2)
    nn1 = sim.max(1).indices
    ids = torch.arange(N, device=desc0.device)[None]
    valid = nn1.gather(1, nn0) == ids
    valid &= best0 > -2.0
    if ratio_test is not None and M > 1:
        top2 = sim.topk(2, dim=2).values
        dist = (2 - 2 * top2.clamp(max=1.0)).clamp(min=0).sqrt()
        valid &= dist[..., 0] < ratio_test * dist[..., 1]
    if min_similarity is not None:
        valid &= best0 >= min_similarity
    matches0 = torch.where(valid, nn0, torch.full_like(nn0, -1))
    scores0 = torch.where(valid, best0, torch.zeros_like(best0))
    return matches0, scores0


class NearestNeighborMatcher:
    """Callable on a list of (features0, features1) dicts -> list of (matches0, scores0) arrays."""

    def __init__(self, conf: dict | None = None):
        self.conf = {**nn_default_conf, **(conf or {})}

    def __call__(self, batch: list[tuple[dict, dict]]) -> list[tuple[np.ndarray, np.ndarray]]:
        dim = batch[0][0]["descriptors"].shape[1]
        d0, m0 = pad_stack([f0["descriptors"] for f0, _ in batch], dim)
        d1, m1 = pad_stack([f1["descriptors"] for _, f1 in batch], dim)
        matches0, scores0 = mutual_nn(
            d0, d1, m0, m1, self.conf["ratio_test"], self.conf["min_similarity"]
        )
        return [
            (
                matches0[b, : len(f0["keypoints"])].numpy(),
                scores0[b, : len(f0["keypoints"])].numpy(),
            )
            for b, (f0, _) in enumerate(batch)
        ]


class FeatureCache:
    """Reads features once per image from ``features.h5`` (bounded by the images of one chunk)."""

    def __init__(self, features_path: Path):
        self.path = features_path
        self.cache: dict[str, dict] = {}

    def __getitem__(self, name: str) -> dict:
        if name not in self.cache:
            self.cache[name] = read_features(self.path, name)
        return self.cache[name]

    def keep_only(self, names: set[str]) -> None:
        self.cache = {k: v for k, v in self.cache.items() if k in names}


def _match_batch(matcher, batch: list[tuple[dict, dict]]) -> list[tuple[np.ndarray, np.ndarray]]:
    return matcher(batch)


def match_pairs(
    matcher: Callable[[list[tuple[dict, dict]]], list[tuple[np.ndarray, np.ndarray]]],
    features_path: Path,
    pairs: list[tuple[str, str]],
    matches_path: Path,
    batch_size: int = 16,
    progress: bool = True,
    desc: str = "matching",
    executor=None,
) -> Path:
    """Match the pairs not yet in ``matches_path`` with a pairwise ``matcher``, batches on
    ``executor`` (default: this process; the matcher is sent to the workers)."""
    # Chunks are cut from the whole pair list, not from what is left to do, so a resumed run
    # batches every pair with the same neighbours as an uninterrupted one (padding changes the
    # rounding of LightGlue's scores), and a chunk is committed whole or not at all.
    # Only a chunk's missing pairs are matched: a resumed run misses whole chunks (each is
    # committed at once), a rerun after photos changed only the pairs of the changed ones.
    done = list_pairs_in_matches(matches_path)
    chunks = [pairs[i : i + CHUNK] for i in range(0, len(pairs), CHUNK)]
    missing = [
        [
            (a, b)
            for a, b in c
            if names_to_pair(a, b) not in done and names_to_pair(b, a) not in done
        ]
        for c in chunks
    ]
    todo = [[c[b : b + batch_size] for b in range(0, len(c), batch_size)] for c in missing if c]
    cache = FeatureCache(Path(features_path))

    def batches():
        for chunk in todo:
            cache.keep_only({n for sub in chunk for p in sub for n in p})
            for sub in chunk:
                yield [(cache[a], cache[c]) for a, c in sub]

    executor = executor or LocalExecutor()
    results = executor.map(_match_batch, batches(), setup=partial(identity, matcher))
    bar = tqdm(
        total=sum(len(p) for c in todo for p in c), desc=desc, unit="pair", disable=not progress
    )
    for chunk in todo:
        with atomic_h5(matches_path) as fd:
            for sub in chunk:
                for (a, c), (m0, s0) in zip(sub, next(results), strict=True):
                    write_matches(fd, a, c, m0, s0)
                bar.update(len(sub))
    bar.close()
    return Path(matches_path)


def indices_to_matches0(idx: np.ndarray, scores: np.ndarray, n0: int):
    """(K, 2) index pairs and (K,) scores -> hloc's ``matches0`` (n0,) and ``scores0`` (n0,)."""
    matches0 = np.full(n0, -1, np.int64)
    scores0 = np.zeros(n0, np.float32)
    matches0[idx[:, 0]] = idx[:, 1]
    scores0[idx[:, 0]] = scores
    return matches0, scores0


class LightGlueMatcher:
    """Pairwise LightGlue with the project's weights, as a matcher callable."""

    def __init__(self, conf: dict | None = None, device: str = "auto"):
        from .models.lightglue import load_lightglue
        from .models.weights import select_device

        conf = dict(conf or {})
        self.batch_size = conf.pop("batch_size", 8)
        self.model = load_lightglue(conf.pop("weights", None), select_device(device), **conf)

    def __call__(self, batch: list[tuple[dict, dict]]) -> list[tuple[np.ndarray, np.ndarray]]:
        from .models.lightglue import match_pairs_batched

        results = match_pairs_batched(self.model, batch, self.batch_size)
        return [
            indices_to_matches0(idx, s, len(f0["keypoints"]))
            for (f0, _), (idx, s) in zip(batch, results, strict=True)
        ]
