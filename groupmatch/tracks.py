"""Tracks inside an image group: pairwise matches merged by union-find.

Observations are (member image, keypoint) pairs, numbered ``offset[i] + keypoint`` with members
in group order. A track is a connected set of at least two observations, with at most one
keypoint per image.

Conflicts (a merge that would put two keypoints of one image in a track) are resolved greedily,
like a Kruskal spanning forest: edges are taken in order of decreasing score (ties, and all edges
when no scores are given, in input order: pairs by (i, j), then match rows in order), and an edge
that would join two sets sharing an image is refused. So every accepted edge is the best one
available when taken, a track never holds two keypoints of an image, and a refused observation
stays in the set it was already in (or in none: -1).

``tracks.h5``: one HDF5 group per image group (``group_key(k)`` = ``"group_000"``...)::

    attrs["members"]   member image names, in group order
    attrs["num_tracks"]
    track_ids/<k>      (N_k,) int64, the track of each keypoint of member k, or -1
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from itertools import combinations, permutations
from pathlib import Path

import h5py
import numpy as np
from scipy.sparse import csr_matrix

from .io import atomic_h5


class UnionFind:
    """Disjoint sets over 0..n-1 with path halving and union by size."""

    def __init__(self, n: int):
        self.parent = list(range(n))
        self.size = [1] * n

    def find(self, x: int) -> int:
        parent = self.parent
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def union(self, a: int, b: int) -> int:
        """Merge the sets of a and b; return the new root."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return ra
        if self.size[ra] < self.size[rb]:
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.size[ra] += self.size[rb]
        return ra

    def roots(self) -> np.ndarray:
        """(n,) int64 root of every element."""
        return np.fromiter((self.find(x) for x in range(len(self.parent))), np.int64)


def _collect_edges(
    num_keypoints: Sequence[int],
    matches: Mapping[tuple[int, int], np.ndarray],
    scores: Mapping[tuple[int, int], np.ndarray] | None,
    offsets: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges as global node ids (E,), (E,), their scores (E,), in the documented order."""
    m = len(num_keypoints)
    parts: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    for (i, j), pair_matches in matches.items():
        i, j = int(i), int(j)
        if not (0 <= i < m and 0 <= j < m) or i == j:
            raise ValueError(f"match pair ({i}, {j}) is not a pair of distinct members of {m}")
        idx = np.asarray(pair_matches)
        if idx.size == 0:
            idx = np.zeros((0, 2), np.int64)
        if idx.ndim != 2 or idx.shape[1] != 2 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"matches of pair ({i}, {j}) must be (K, 2) integers, got {idx.shape}")
        if scores is not None:
            if (i, j) not in scores:
                raise ValueError(f"no scores for the matches of pair ({i}, {j})")
            s = np.asarray(scores[(i, j)], np.float64).reshape(-1)
            if len(s) != len(idx):
                raise ValueError(f"{len(s)} scores for {len(idx)} matches of pair ({i}, {j})")
        else:
            s = np.ones(len(idx))
        for col, img in ((0, i), (1, j)):
            if len(idx) and (idx[:, col].min() < 0 or idx[:, col].max() >= num_keypoints[img]):
                raise ValueError(
                    f"matches of pair ({i}, {j}) index keypoints outside member {img}'s "
                    f"{num_keypoints[img]}"
                )
        if i > j:
            i, j, idx = j, i, idx[:, ::-1]
        parts.setdefault((i, j), []).append((idx.astype(np.int64), s))
    src, dst, score = [], [], []
    for i, j in sorted(parts):
        for idx, s in parts[(i, j)]:
            src.append(idx[:, 0] + offsets[i])
            dst.append(idx[:, 1] + offsets[j])
            score.append(s)
    if not src:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(src), np.concatenate(dst), np.concatenate(score)


def build_tracks(
    num_keypoints: Sequence[int],
    matches: Mapping[tuple[int, int], np.ndarray],
    scores: Mapping[tuple[int, int], np.ndarray] | None = None,
) -> list[np.ndarray]:
    """Merge the pairwise matches of a group's M members into tracks.

    Args:
        num_keypoints: number of keypoints N_i of each member.
        matches: per member pair (i, j), either order, (K, 2) keypoint indices (in i, in j).
        scores: optional, with the same keys as ``matches``: (K,) match confidences; higher
            edges are merged first.
    Returns:
        per member an (N_i,) int64 array of track ids, -1 for keypoints in no track. Ids are
        consecutive from 0, ordered by each track's smallest (member, keypoint) observation.
    """
    num_keypoints = [int(n) for n in num_keypoints]
    if any(n < 0 for n in num_keypoints):
        raise ValueError(f"negative keypoint count in {num_keypoints}")
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)]).astype(np.int64)
    image_of = np.repeat(np.arange(len(num_keypoints)), num_keypoints)
    src, dst, score = _collect_edges(num_keypoints, matches, scores, offsets)

    uf = UnionFind(int(offsets[-1]))
    # The images in each set, as a bit mask on its root (Python ints: any group size).
    images = [1 << int(i) for i in image_of]
    for e in np.argsort(-score, kind="stable"):
        ra, rb = uf.find(int(src[e])), uf.find(int(dst[e]))
        if ra == rb or images[ra] & images[rb]:
            continue
        root = uf.union(ra, rb)
        images[root] = images[ra] | images[rb]

    roots = uf.roots()
    in_track = np.bincount(roots, minlength=len(roots))[roots] >= 2
    ids = np.full(len(roots), -1, np.int64)
    if in_track.any():
        # Nodes are numbered in (member, keypoint) order, so a root's first occurrence among
        # tracked nodes is its track's smallest observation.
        tracked = np.flatnonzero(in_track)
        uniq, first, inverse = np.unique(roots[tracked], return_index=True, return_inverse=True)
        rank = np.empty(len(uniq), np.int64)
        rank[np.argsort(first)] = np.arange(len(uniq))
        ids[tracked] = rank[inverse.reshape(-1)]
    return [ids[offsets[i] : offsets[i + 1]].copy() for i in range(len(num_keypoints))]


def track_mates(track_ids: Sequence[np.ndarray]) -> np.ndarray:
    """(M, T) int64 table: the keypoint of member k in track t, or -1.

    Raises ValueError if a member has two keypoints in one track.
    """
    num_tracks = max((int(t.max()) + 1 for t in track_ids if len(t)), default=0)
    table = np.full((len(track_ids), num_tracks), -1, np.int64)
    for k, t in enumerate(track_ids):
        t = np.asarray(t)
        kp = np.flatnonzero(t >= 0)
        if len(np.unique(t[kp])) != len(kp):
            raise ValueError(f"member {k} has two keypoints in one track")
        table[k, t[kp]] = kp
    return table


def mate_table(
    track_ids: Sequence[np.ndarray], i: int, j: int, mates: np.ndarray | None = None
) -> np.ndarray:
    """(N_i,) int64: for every keypoint of member i, its mate in member j (same track), or -1.

    ``mates`` is :func:`track_mates`'s table, to reuse across many (i, j).
    """
    if mates is None:
        mates = track_mates(track_ids)
    t = np.asarray(track_ids[i], np.int64)
    if mates.shape[1] == 0:
        return np.full(len(t), -1, np.int64)
    return np.where(t >= 0, mates[j][np.maximum(t, 0)], -1)


def track_links(
    track_ids: Sequence[np.ndarray], ordered: bool = False
) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """Every pair of observations that share a track, per member pair: ``(i, j, u, v)`` with
    ``u`` (K,) keypoints of member i and ``v`` (K,) their mates in member j, ``i < j`` (both
    orders with ``ordered``); member pairs without a shared track are skipped."""
    table = track_mates(track_ids)
    for i, j in (permutations if ordered else combinations)(range(len(track_ids)), 2):
        mates = mate_table(track_ids, i, j, table)
        u = np.flatnonzero(mates >= 0)
        if len(u):
            yield i, j, u, mates[u]


def mate(track_ids: Sequence[np.ndarray], i: int, u: int, j: int) -> int:
    """The keypoint of member j in the track of keypoint u of member i, or -1."""
    t = int(track_ids[i][u])
    if t < 0:
        return -1
    hits = np.flatnonzero(np.asarray(track_ids[j]) == t)
    return int(hits[0]) if len(hits) else -1


def track_stats(track_ids: Sequence[np.ndarray]) -> dict:
    """Number of tracks and of observations in them, mean length, histogram {length: count}."""
    ids = np.concatenate([np.asarray(t, np.int64) for t in track_ids] + [np.zeros(0, np.int64)])
    ids = ids[ids >= 0]
    lengths = np.bincount(ids)
    lengths = lengths[lengths > 0]
    return {
        "num_tracks": int(len(lengths)),
        "num_observations": int(lengths.sum()),
        "mean_length": float(lengths.mean()) if len(lengths) else 0.0,
        "length_histogram": {int(k): int(v) for k, v in sorted(Counter(lengths.tolist()).items())},
    }


def track_covisibility(track_ids: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) float32 co-visibility of N images from the tracks (or 3D points) each observes.

    ``O[i, j] = |P_i & P_j| / min(|P_i|, |P_j|)``, with P_i the set of ids >= 0 in
    ``track_ids[i]`` (an image observing one id twice counts it once): MegaDepth's overlap
    (D2-Net), which CoMatcher's grouping thresholds are read on. Symmetric, diagonal 1, 0 where
    either image observes nothing. One sparse product: linear in the observations.
    """
    n = len(track_ids)
    rows = np.concatenate([np.full(len(t), k, np.int64) for k, t in enumerate(track_ids)] + [[]])
    ids = np.concatenate([np.asarray(t, np.int64).ravel() for t in track_ids] + [[]])
    keep = ids >= 0
    rows = rows[keep].astype(np.int64)
    _, ids = np.unique(ids[keep].astype(np.int64), return_inverse=True)
    incidence = csr_matrix(
        (np.ones(len(ids), np.float32), (rows, ids.ravel())),
        shape=(n, int(ids.max(initial=-1)) + 1),
    )
    incidence.sum_duplicates()
    incidence.data[:] = 1.0
    shared = (incidence @ incidence.T).toarray()
    counts = np.diag(shared).copy()
    out = shared / np.maximum(np.minimum.outer(counts, counts), 1.0)
    np.fill_diagonal(out, 1.0)
    return out.astype(np.float32)


def group_key(index: int) -> str:
    """HDF5 key of the k-th image group in ``tracks.h5``."""
    return f"group_{index:03d}"


def _write_group(
    fd: h5py.File | h5py.Group,
    group_name: str,
    member_names: Sequence[str],
    track_ids: Sequence[np.ndarray],
) -> None:
    if group_name in fd:
        del fd[group_name]
    grp = fd.create_group(group_name)
    grp.attrs["members"] = [str(n) for n in member_names]
    grp.attrs["num_tracks"] = track_stats(track_ids)["num_tracks"]
    sub = grp.create_group("track_ids")
    for k, t in enumerate(track_ids):
        sub.create_dataset(str(k), data=np.asarray(t, np.int64))


def write_tracks(
    h5: h5py.File | h5py.Group | Path | str,
    group_name: str,
    member_names: Sequence[str],
    track_ids: Sequence[np.ndarray],
) -> None:
    """Write (or replace) one image group's tracks, into an open file or a path (atomically)."""
    if len(member_names) != len(track_ids):
        raise ValueError(f"{len(member_names)} member names for {len(track_ids)} track arrays")
    if isinstance(h5, (h5py.File, h5py.Group)):
        _write_group(h5, group_name, member_names, track_ids)
    else:
        with atomic_h5(h5) as fd:
            _write_group(fd, group_name, member_names, track_ids)


def _members(grp: h5py.Group) -> list[str]:
    return [n.decode() if isinstance(n, bytes) else str(n) for n in grp.attrs["members"]]


def read_tracks(path: Path | str, group_name: str) -> tuple[list[str], list[np.ndarray]]:
    """One image group's (member names, per-member int64 track ids)."""
    with h5py.File(path, "r") as fd:
        if group_name not in fd:
            raise KeyError(f"image group {group_name!r} is not in {path}")
        grp = fd[group_name]
        names = _members(grp)
        track_ids = [grp["track_ids"][str(k)][()].astype(np.int64) for k in range(len(names))]
    return names, track_ids


def list_track_groups(path: Path | str) -> list[str]:
    """The image-group keys stored in a tracks file, sorted (empty if it does not exist)."""
    path = Path(path)
    if not path.exists():
        return []
    with h5py.File(path, "r") as fd:
        return sorted(k for k in fd.keys() if "track_ids" in fd[k])


def track_group_members(path: Path | str) -> dict[str, list[str]]:
    """The member names of every image group of a tracks file, by key."""
    path = Path(path)
    if not path.exists():
        return {}
    with h5py.File(path, "r") as fd:
        return {key: _members(fd[key]) for key in fd.keys() if "track_ids" in fd[key]}


def prune_tracks(path: Path | str, names: set[str] | Sequence[str]) -> int:
    """Delete from a tracks file every group with a member in ``names``; returns how many."""
    names = set(names)
    gone = [k for k, members in track_group_members(path).items() if names & set(members)]
    if gone:
        with atomic_h5(path) as fd:
            for key in gone:
                del fd[key]
    return len(gone)


def renumber_tracks(path: Path | str, groups: Sequence[Sequence[str]]) -> int:
    """Keep the stored tracks of every group of ``groups`` (same members, same order) that a
    tracks file holds under any key, moved to that group's key; drop the rest. After the
    photos changed, groups that did not change keep their tracks. Returns how many were kept."""
    stored = track_group_members(path)
    if not stored:
        return 0
    key_of = {tuple(members): key for key, members in stored.items()}
    # new key -> old key of every group kept
    moves = {group_key(k): key_of[tuple(g)] for k, g in enumerate(groups) if tuple(g) in key_of}
    if set(moves) == set(stored) and all(new == old for new, old in moves.items()):
        return len(moves)  # nothing moves
    kept = {new: read_tracks(path, old) for new, old in moves.items()}
    with atomic_h5(path) as fd:
        for key in list(fd.keys()):
            del fd[key]
        for key, (members, ids) in kept.items():
            _write_group(fd, key, members, ids)
    return len(kept)
