"""The matching schedule: which matcher computes each co-visible pair, exactly once.

Given the groups and the co-visible pairs (edges of the overlap graph):

- a pair inside a group is matched while connecting that group (pairwise LightGlue);
- the pairs between two groups A and B are matched by CoMatcher passes of one group (the
  sources) against each image of the other (the target). The direction is chosen per group
  pair to need the fewest passes (ties: the group created first is the source), so every pair
  between A and B is covered by exactly one pass.
- Sources that are not co-visible with the target are dropped from the pass's *inputs*: they
  cannot see the target, so their attention over it is noise that the multi-view correlation
  would spread to their track mates, and each source costs a forward pass of its own.
- A pass left with one source is a plain pairwise LightGlue match.
- Optionally (``pass_edges``, the pipeline's ``matcher.pass_min_overlap`` and
  ``pass_max_overlap``) only some pairs between groups may be in a pass, e.g. those the overlap
  estimate sees as co-visible but not as easy; the others (retrieval's candidates that may be
  look-alikes, and pairs LightGlue alone matches well) are matched pairwise.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pass:
    """One groupwise forward pass: ``sources`` (image indices, group order) against ``target``."""

    group: int
    sources: tuple[int, ...]
    target: int

    @property
    def pairs(self) -> list[tuple[int, int]]:
        return [(s, self.target) for s in self.sources]


@dataclass
class Schedule:
    intra: dict[int, list[tuple[int, int]]]  # group index -> its member pairs (connecting)
    passes: list[Pass]  # cross-group passes, >= 2 sources each (CoMatcher)
    pairwise: list[tuple[int, int]]  # cross-group pairs left with a single source (LightGlue)

    def all_pairs(self) -> list[tuple[int, int]]:
        out = [p for pairs in self.intra.values() for p in pairs]
        out += [p for ps in self.passes for p in ps.pairs]
        return out + list(self.pairwise)


def _key(i: int, j: int) -> tuple[int, int]:
    return (i, j) if i < j else (j, i)


def make_schedule(
    groups: Sequence[Sequence[int]],
    edges: Iterable[tuple[int, int]],
    pass_edges: Iterable[tuple[int, int]] | None = None,
) -> Schedule:
    """Plan the matching of every edge (co-visible pair, either order) exactly once. With
    ``pass_edges`` only those of the edges between groups go into passes (and choose each
    group pair's direction); the other edges between groups are matched pairwise."""
    group_of = {img: g for g, members in enumerate(groups) for img in members}
    edge_set = {_key(i, j) for i, j in edges if i != j}
    missing = {i for e in edge_set for i in e} - set(group_of)
    if missing:
        raise ValueError(f"images {sorted(missing)} are in an edge but in no group")
    in_passes = edge_set if pass_edges is None else edge_set & {_key(i, j) for i, j in pass_edges}
    neighbours: dict[int, set[int]] = defaultdict(set)
    for i, j in in_passes:
        neighbours[i].add(j)
        neighbours[j].add(i)

    intra: dict[int, list[tuple[int, int]]] = {g: [] for g in range(len(groups))}
    between: dict[tuple[int, int], list[tuple[int, int]]] = defaultdict(list)
    for i, j in sorted(edge_set):
        gi, gj = group_of[i], group_of[j]
        if gi == gj:
            intra[gi].append((i, j))
        else:
            between[_key(gi, gj)].append((i, j))

    passes: list[Pass] = []
    pairwise: list[tuple[int, int]] = []
    for (ga, gb), all_pairs in sorted(between.items()):
        pairs = [p for p in all_pairs if p in in_passes]
        pairwise += [p for p in all_pairs if p not in in_passes]
        targets_in_b = {x for p in pairs for x in p if group_of[x] == gb}
        targets_in_a = {x for p in pairs for x in p if group_of[x] == ga}
        src = ga if len(targets_in_b) <= len(targets_in_a) else gb
        targets = sorted(targets_in_b if src == ga else targets_in_a)
        for t in targets:
            sources = tuple(m for m in groups[src] if m in neighbours[t])
            if len(sources) == 1:
                pairwise.append((sources[0], t))
            else:
                passes.append(Pass(src, sources, t))
    return Schedule(intra, passes, pairwise)


def covisible_edges(
    edges: Iterable[tuple[int, int]],
    overlap: np.ndarray,
    min_overlap: float,
    max_overlap: float = 1.0,
) -> list[tuple[int, int]]:
    """The edges to which the overlap estimate (n x n) gives at least ``min_overlap`` and at
    most ``max_overlap``, the larger way."""
    return [
        (i, j) for i, j in edges if min_overlap <= max(overlap[i, j], overlap[j, i]) <= max_overlap
    ]


def schedule_stats(schedule: Schedule) -> dict:
    return {
        "intra_pairs": sum(len(p) for p in schedule.intra.values()),
        "passes": len(schedule.passes),
        "pass_pairs": sum(len(p.sources) for p in schedule.passes),
        "pairwise_pairs": len(schedule.pairwise),
    }
