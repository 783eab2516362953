"""Connecting: member pairs matched, verified and merged into tracks that are truly consistent."""

import numpy as np
import pytest

from groupmatch.connecting import connect_group, run
from groupmatch.features import extract
from groupmatch.io import read_features, read_matches
from groupmatch.matching import NearestNeighborMatcher
from groupmatch.synthetic.geometry import load_ground_truth, project_keypoints_from_gt
from groupmatch.tracks import read_tracks, track_links


def track_precision(names, feats, track_ids, gt, px=3.0):
    """Fraction of observation pairs in one track that truly correspond within ``px``."""
    good = total = 0
    for i, j, u, v in track_links(track_ids, ordered=True):
        uv, visible = project_keypoints_from_gt(gt, names[i], names[j], feats[i]["keypoints"][u])
        err = np.linalg.norm(uv - feats[j]["keypoints"][v], axis=1)
        good += int(((err < px) & visible).sum())
        total += len(u)
    return good / max(total, 1), total


@pytest.fixture(scope="module")
def group_features(synth_scene, tmp_path_factory):
    names = ["004.png", "005.png", "006.png", "007.png"]
    path = tmp_path_factory.mktemp("feats") / "features.h5"
    extract(
        synth_scene / "images", path, {"type": "sift", "max_keypoints": 1024}, names, progress=False
    )
    return names, [read_features(path, n) for n in names], path


def test_tracks_are_precise_on_a_synthetic_group(synth_scene, group_features):
    names, feats, _ = group_features
    track_ids, verified = connect_group(feats, NearestNeighborMatcher({"ratio_test": 0.8}))
    assert sorted(verified) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    gt = load_ground_truth(synth_scene)
    precision, observed = track_precision(names, feats, track_ids, gt)
    assert observed > 500
    assert precision >= 0.95
    for k, ids in enumerate(track_ids):  # one keypoint per image per track
        real = ids[ids > -1]
        assert len(real) == len(np.unique(real)), k


@pytest.mark.parametrize("first", [4, 10])
def test_lightglue_tracks_are_precise(synth_scene, tmp_path, first):
    from groupmatch.matching import LightGlueMatcher

    names = [f"{k:03d}.png" for k in range(first, first + 4)]
    path = tmp_path / "features.h5"
    extract(synth_scene / "images", path, {"type": "disk", "max_keypoints": 1024}, names)
    feats = [read_features(path, n) for n in names]
    matcher = LightGlueMatcher({}, device="cpu")
    gt = load_ground_truth(synth_scene)
    track_ids, verified = connect_group(feats, matcher)
    precision, observed = track_precision(names, feats, track_ids, gt)
    # measured: 0.967 (6138 pairs) and 0.957 (5878); with every verified match 0.942 and 0.927
    assert observed > 5000 and precision >= 0.95
    everything, _ = connect_group(feats, matcher, min_track_score=0.0)
    assert track_precision(names, feats, everything, gt)[0] < precision
    # the matches left out of tracks are still verified matches for matches.h5
    assert sum((m0 > -1).sum() for m0, _ in verified.values()) > observed / 2


def test_run_writes_tracks_and_verified_matches(group_features, tmp_path):
    names, feats, features_path = group_features
    groups = [names[:3], names[3:]]  # the group of one has nothing to connect
    lookup = dict(zip(names, feats, strict=True))
    tracks, matches = tmp_path / "tracks.h5", tmp_path / "matches.h5"
    run(
        groups,
        lookup.__getitem__,
        NearestNeighborMatcher({"ratio_test": 0.8}),
        tracks,
        matches,
        progress=False,
    )
    members, track_ids = read_tracks(tracks, "group_000")
    assert members == names[:3]
    idx, _ = read_matches(matches, names[0], names[2])
    # verified matches join keypoints of one track (but for the few refused as conflicts)
    same = (track_ids[0][idx[:, 0]] == track_ids[2][idx[:, 1]]) & (track_ids[0][idx[:, 0]] > -1)
    assert len(idx) > 100
    assert same.mean() > 0.95
    with pytest.raises(KeyError):
        read_matches(matches, names[0], names[3])


def test_a_group_whose_matches_are_gone_is_connected_again(group_features, tmp_path):
    # tracks.h5 kept, matches.h5 deleted: the group is not done (it was a KeyError downstream)
    names, feats, _ = group_features
    lookup = dict(zip(names, feats, strict=True))
    tracks, matches = tmp_path / "tracks.h5", tmp_path / "matches.h5"
    matcher = NearestNeighborMatcher({"ratio_test": 0.8})
    run([names[:3]], lookup.__getitem__, matcher, tracks, matches, progress=False)
    before = read_matches(matches, names[0], names[2])
    stamp = tracks.stat().st_mtime_ns
    run([names[:3]], lookup.__getitem__, matcher, tracks, matches, progress=False)
    assert tracks.stat().st_mtime_ns == stamp  # done: left alone
    matches.unlink()
    run([names[:3]], lookup.__getitem__, matcher, tracks, matches, progress=False)
    for a, b in ((names[0], names[1]), (names[0], names[2]), (names[1], names[2])):
        read_matches(matches, a, b)  # every member pair is back
    np.testing.assert_array_equal(read_matches(matches, names[0], names[2])[0], before[0])
