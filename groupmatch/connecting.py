"""The connecting stage: inside each group, match all member pairs, verify them geometrically and
merge the inliers into intra-group tracks (``tracks.h5``); the member pairs' verified matches are
also the intra-group part of ``matches.h5``.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from .colmap_db import verify_pair
from .config import ConnectingConfig
from .io import atomic_h5, names_to_pair, pair_contexts, write_matches
from .tracks import build_tracks, group_key, list_track_groups, renumber_tracks, write_tracks

PairMatcher = Callable[[list[tuple[dict, dict]]], list[tuple[np.ndarray, np.ndarray]]]


# Verified matches below this score (LightGlue's match probability) stay out of the tracks: on
# synthetic groups of four (DISK 1024) track precision at 3 px is 0.942 / 0.927 with every
# verified match and 0.967 / 0.957 from 0.5 up, for 4-5% fewer observation pairs and the same
# mean track length. Wrong mates mislead Source Cross and the correlation; the matches still go
# to matches.h5 and verification.
DEFAULT_MIN_TRACK_SCORE = ConnectingConfig.min_track_score


def default_camera(features: dict) -> pycolmap.Camera:
    """COLMAP's guess for an image without calibration: focal 1.2 x the longest side."""
    w, h = (int(v) for v in features["image_size"])
    return pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=w, height=h, params=[1.2 * max(w, h), w / 2, h / 2]
    )


def connect_group(
    features: Sequence[dict],
    matcher: PairMatcher,
    cameras: Sequence[pycolmap.Camera] | None = None,
    seed: int = 0,
    max_error: float = 4.0,
    min_track_score: float = DEFAULT_MIN_TRACK_SCORE,
) -> tuple[list[np.ndarray], dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]]:
    """Tracks of one group from its members' features (``io.read_features`` dicts).

    Returns the track id of every keypoint of every member ((N_k,) int64, -1 for none) and, per
    member pair (i, j), i < j, the verified ``matches0`` (N_i,) and ``scores0`` (N_i,) (outliers
    set to -1), ready for ``matches.h5``. Only verified matches scoring at least
    ``min_track_score`` join tracks; all verified matches are returned.
    """
    cameras = cameras or [default_camera(f) for f in features]
    pairs = list(itertools.combinations(range(len(features)), 2))
    raw = matcher([(features[i], features[j]) for i, j in pairs]) if pairs else []
    inliers: dict[tuple[int, int], np.ndarray] = {}
    scores: dict[tuple[int, int], np.ndarray] = {}
    verified: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for (i, j), (m0, s0) in zip(pairs, raw, strict=True):
        idx = np.stack([np.flatnonzero(m0 > -1), m0[m0 > -1]], -1).astype(np.int64)
        tvg = verify_pair(
            cameras[i],
            features[i]["keypoints"],
            cameras[j],
            features[j]["keypoints"],
            idx,
            max_error=max_error,
            seed=seed,
        )
        good = np.asarray(tvg.inlier_matches, np.int64).reshape(-1, 2)
        keep0 = np.full(len(m0), -1, np.int64)
        keep0[good[:, 0]] = good[:, 1]
        verified[(i, j)] = (keep0, np.where(keep0 > -1, s0, 0).astype(np.float32))
        good_scores = s0[good[:, 0]] if len(good) else np.zeros(0, np.float32)
        confident = good_scores >= min_track_score
        inliers[(i, j)] = good[confident]
        scores[(i, j)] = good_scores[confident]
    track_ids = build_tracks([len(f["keypoints"]) for f in features], inliers, scores)
    return track_ids, verified


def run(
    groups: Sequence[Sequence[str]],
    read: Callable[[str], dict],
    matcher: PairMatcher,
    tracks_path: Path,
    matches_path: Path,
    cameras: dict[str, pycolmap.Camera] | None = None,
    seed: int = 0,
    max_error: float = 4.0,
    progress: bool = True,
    min_track_score: float = DEFAULT_MIN_TRACK_SCORE,
) -> int:
    """Connect every group of two or more images not yet in ``tracks_path``; returns how many
    were connected in this call.

    ``read(name)`` returns an image's features. Each group's tracks and its verified member
    pairs are committed together, so an interrupted run resumes at the first unfinished group.
    A group stored with the same members (under any key: the photos changed and the groups
    were renumbered) keeps its tracks.
    """
    renumber_tracks(tracks_path, [list(g) for g in groups])
    # a group is done when its tracks and its member pairs' matches (matched as this group's,
    # not as another group's or pass's) are both stored; matches.h5 may have been deleted since
    with_tracks = set(list_track_groups(tracks_path))
    contexts = pair_contexts(matches_path)

    def done(k: int, members: Sequence[str]) -> bool:
        context = group_context(members)
        return group_key(k) in with_tracks and all(
            contexts.get(names_to_pair(a, b), "") == context
            for a, b in itertools.combinations(members, 2)
        )

    todo = [(k, g) for k, g in enumerate(groups) if len(g) > 1 and not done(k, g)]
    for k, members in tqdm(todo, desc="connecting", unit="group", disable=not progress):
        feats = [read(n) for n in members]
        cams = [cameras[n] for n in members] if cameras else None
        track_ids, verified = connect_group(feats, matcher, cams, seed, max_error, min_track_score)
        context = group_context(members)
        with atomic_h5(matches_path) as fd:
            for (i, j), (m0, s0) in verified.items():
                write_matches(fd, members[i], members[j], m0, s0, context)
        write_tracks(tracks_path, group_key(k), list(members), track_ids)
    return len(todo)


def group_context(members: Sequence[str]) -> str:
    """The ``context`` of a member pair in ``matches.h5``: the group it was matched in."""
    return json.dumps({"group": list(members)})


def intra_pair_keys(groups: Sequence[Sequence[str]]) -> set[str]:
    return {names_to_pair(a, b) for g in groups for a, b in itertools.combinations(g, 2)}
