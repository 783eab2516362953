"""The groupwise matching stage: CoMatcher passes of a group's sources against a target.

Follows a :class:`groupmatch.schedule.Schedule`: every pass writes the matches of all its
(source, target) pairs to ``matches.h5`` (as ``source/target``, ``matches0`` over the source's
keypoints); pairs left with one source go through pairwise LightGlue. Passes whose pairs are all
stored already are skipped, so an interrupted run resumes. With ``rematch_below``, a pass pair
the overlap stage estimates as co-visible and left with fewer matches than that is matched
again on its own by pairwise LightGlue, and keeps whichever result has more matches
(:func:`rematch_weak_pairs`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from .executor import LocalExecutor, identity
from .io import atomic_h5, delete_pairs, names_to_pair, pair_contexts, write_matches
from .matching import match_pairs
from .schedule import Pass, Schedule
from .tracks import group_key, read_tracks, track_group_members

CHUNK = 16  # passes per atomic commit of matches.h5
# attribute of a pass pair that rematch_weak_pairs checked: which matcher's result it keeps
REMATCHED = "rematched"


def _num_matches(pair) -> int:
    """Matches of a stored pair (an h5 group with ``matches0``)."""
    return int((pair["matches0"][()] > -1).sum())


def _stored(done: set[str], a: str, b: str) -> bool:
    return names_to_pair(a, b) in done or names_to_pair(b, a) in done


def _reverse(pair: str) -> str:
    a, b = pair.split("/")
    return f"{b}/{a}"


def _pass_context(group: Sequence[str], names: Sequence[str], p: Pass) -> str:
    """The ``context`` of a pass's pairs in ``matches.h5``: its group, sources and target."""
    sources = [names[s] for s in p.sources]
    return json.dumps({"group": list(group), "sources": sources, "target": names[p.target]})


def _match_pass(comatcher, item: tuple[dict, list[dict], list[np.ndarray]]) -> list:
    from .models.comatcher import match_group_matches0

    return match_group_matches0(comatcher, *item)


def run(
    schedule: Schedule,
    names: Sequence[str],
    read: Callable[[str], dict],
    comatcher,
    pairwise_matcher,
    features_path: Path,
    tracks_path: Path,
    matches_path: Path,
    progress: bool = True,
    executor=None,
    rematch_below: int = 0,
    covisible: np.ndarray | None = None,
) -> dict:
    """Run the cross-group part of ``schedule`` (indices into ``names``), the passes and the
    pairwise rest on ``executor`` (default: this process); returns counts. rematch_below: see
    :func:`rematch_weak_pairs` (0: off), for the pass pairs :func:`pass_pairs` gives with
    ``covisible`` (the overlap estimate, ``len(names)`` square; None: every pass pair).

    A stored pair is kept only when it was matched the way this schedule matches it (the same
    pass of the same group, or on its own): after the photos changed, the passes of groups
    that did not change are not run again."""
    members = track_group_members(tracks_path)
    contexts = pair_contexts(matches_path)
    pass_context = {
        id(p): _pass_context(members[group_key(p.group)], names, p) for p in schedule.passes
    }
    wanted = {
        names_to_pair(names[s], names[p.target]): pass_context[id(p)]
        for p in schedule.passes
        for s in p.sources
    }
    wanted.update({names_to_pair(names[a], names[b]): None for a, b in schedule.pairwise})
    stale = [
        key
        for pair, context in wanted.items()
        for key in (pair, _reverse(pair))
        if key in contexts and contexts[key] != context
    ]
    delete_pairs(matches_path, stale)
    done = set(contexts) - set(stale)
    todo = [
        p
        for p in schedule.passes
        if not all(_stored(done, names[s], names[p.target]) for s in p.sources)
    ]
    track_cache: dict[int, dict[str, np.ndarray]] = {}

    def source_tracks(group: int, sources: Sequence[str]) -> list[np.ndarray]:
        if group not in track_cache:
            members, ids = read_tracks(tracks_path, group_key(group))
            track_cache[group] = dict(zip(members, ids, strict=True))
        return [track_cache[group][s] for s in sources]

    def pass_inputs():
        for p in todo:
            sources = [names[s] for s in p.sources]
            yield read(names[p.target]), [read(s) for s in sources], source_tracks(p.group, sources)

    executor = executor or LocalExecutor()
    results = executor.map(_match_pass, pass_inputs(), setup=partial(identity, comatcher))
    bar = tqdm(total=len(todo), desc="groupwise", unit="pass", disable=not progress)
    for start in range(0, len(todo), CHUNK):
        with atomic_h5(matches_path) as fd:
            for p in todo[start : start + CHUNK]:
                target = names[p.target]
                for s, (m0, s0) in zip(p.sources, next(results), strict=True):
                    write_matches(fd, names[s], target, m0, s0, pass_context[id(p)])
                bar.update()
    bar.close()
    rematched = rematch_weak_pairs(
        pairwise_matcher,
        features_path,
        matches_path,
        pass_pairs(schedule, names, covisible),
        rematch_below,
        progress,
        executor,
    )
    pairwise = [(names[a], names[b]) for a, b in schedule.pairwise]
    match_pairs(
        pairwise_matcher,
        features_path,
        pairwise,
        matches_path,
        progress=progress,
        executor=executor,
    )
    return {
        "passes": len(schedule.passes),
        "passes_run": len(todo),
        "pairwise": len(pairwise),
        **rematched,
    }


def pass_pairs(
    schedule: Schedule, names: Sequence[str], covisible: np.ndarray | None = None
) -> list[tuple[str, str]]:
    """The (source, target) pairs of the schedule's passes, in pass order; with ``covisible``
    (an n x n overlap estimate over ``names``), only those it gives above 0 either way.

    The gate for rematching: weak pass pairs the overlap stage sees nothing common in are
    mostly views that do not overlap, where a second match costs a LightGlue pair for little
    (the wide kangaroo subset matches all its pairs: its 47 weak pass pairs all estimate 0, and
    LightGlue verifies 3 of them; on south-building 365 of 366 weak pass pairs estimate above
    0)."""
    return [
        (names[s], names[t])
        for p in schedule.passes
        for s, t in p.pairs
        if covisible is None or max(covisible[s, t], covisible[t, s]) > 0
    ]


def rematch_weak_pairs(
    pairwise_matcher,
    features_path: Path,
    matches_path: Path,
    pairs: Sequence[tuple[str, str]],
    below: int,
    progress: bool = True,
    executor=None,
) -> dict[str, int]:
    """Match again on their own, with ``pairwise_matcher``, the stored pass pairs (source,
    target) that have fewer than ``below`` matches, and keep whichever result has more
    matches. A pass can leave a hard pair with few matches where LightGlue alone finds more
    (an easy source sharing the target's copy); this keeps such a pair from being lost at a
    pairwise matcher's cost on the few pairs it checks.

    The pair keeps its pass's ``context`` (so later runs keep it like any pass pair) and gets
    the attribute ``rematched`` (``"lightglue"`` or ``"comatcher"``, the result it kept); a
    pair that has it is not checked again, so an interrupted run resumes. Returns the number of
    pairs checked (``rematched``) and of those that took LightGlue's matches
    (``rematch_replaced``), counted over ``pairs``."""
    if below <= 0 or not pairs:
        return {"rematched": 0, "rematch_replaced": 0}
    scratch = matches_path.with_name(f"{matches_path.stem}.rematch.h5")
    scratch.unlink(missing_ok=True)  # a killed run's: its photos may have changed since
    kept: dict[str, str] = {}  # pair key -> the result it keeps, for the pairs checked
    weak: dict[tuple[str, str], int] = {}  # pair -> the pass's number of matches
    with h5py.File(matches_path, "r") as fd:  # a pass writes its pairs as source/target
        for a, b in pairs:
            key = names_to_pair(a, b)
            grp = fd.get(key)
            if grp is None:
                continue
            if REMATCHED in grp.attrs:
                kept[key] = str(grp.attrs[REMATCHED])
            elif (n := _num_matches(grp)) < below:
                weak[a, b] = n
    if weak:
        match_pairs(
            pairwise_matcher,
            features_path,
            list(weak),
            scratch,
            progress=progress,
            desc="rematching",
            executor=executor,
        )
        with atomic_h5(matches_path) as fd, h5py.File(scratch, "r") as other:
            for (a, b), ours in weak.items():
                key = names_to_pair(a, b)
                theirs = other[key]
                kept[key] = "lightglue" if _num_matches(theirs) > ours else "comatcher"
                if kept[key] == "lightglue":
                    context = fd[key].attrs.get("context")
                    m0, s0 = theirs["matches0"][()], theirs["matching_scores0"][()]
                    write_matches(fd, a, b, m0, s0, context)
                fd[key].attrs[REMATCHED] = kept[key]
        scratch.unlink()
    return {
        "rematched": len(kept),
        "rematch_replaced": sum(k == "lightglue" for k in kept.values()),
    }
