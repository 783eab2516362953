"""The groupwise matching stage: CoMatcher passes of a group's sources against a target.

Follows a :class:`groupmatch.schedule.Schedule`: every pass writes the matches of all its
(source, target) pairs to ``matches.h5`` (as ``source/target``, ``matches0`` over the source's
keypoints); pairs left with one source go through pairwise LightGlue. Passes whose pairs are all
stored already are skipped, so an interrupted run resumes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .io import atomic_h5, list_pairs_in_matches, names_to_pair, write_matches
from .matching import match_pairs
from .schedule import Schedule
from .tracks import group_key, read_tracks

CHUNK = 16  # passes per atomic commit of matches.h5


def _stored(done: set[str], a: str, b: str) -> bool:
    return names_to_pair(a, b) in done or names_to_pair(b, a) in done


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
) -> dict:
    """Run the cross-group part of ``schedule`` (indices into ``names``); returns counts."""
    from .models.comatcher import match_group_matches0

    done = list_pairs_in_matches(matches_path)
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

    bar = tqdm(total=len(todo), desc="groupwise", unit="pass", disable=not progress)
    for start in range(0, len(todo), CHUNK):
        with atomic_h5(matches_path) as fd:
            for p in todo[start : start + CHUNK]:
                sources = [names[s] for s in p.sources]
                target = names[p.target]
                source_feats = [read(s) for s in sources]
                results = match_group_matches0(
                    comatcher, read(target), source_feats, source_tracks(p.group, sources)
                )
                for s, (m0, s0) in zip(sources, results, strict=True):
                    write_matches(fd, s, target, m0, s0)
                bar.update()
    bar.close()
    pairwise = [(names[a], names[b]) for a, b in schedule.pairwise]
    match_pairs(pairwise_matcher, features_path, pairwise, matches_path, progress=progress)
    return {"passes": len(schedule.passes), "passes_run": len(todo), "pairwise": len(pairwise)}
