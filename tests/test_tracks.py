"""Intra-group tracks: union-find on hand-made match graphs, conflicts, mates, tracks.h5."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from groupmatch.tracks import (
    UnionFind,
    build_tracks,
    group_key,
    list_track_groups,
    mate,
    mate_table,
    read_tracks,
    track_links,
    track_mates,
    track_stats,
    write_tracks,
)


def m(*rows):
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def assert_tracks(got, expected):
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        assert g.dtype == np.int64
        np.testing.assert_array_equal(g, np.array(e, np.int64))


# ---------------------------------------------------------------- union-find


def test_union_find():
    uf = UnionFind(6)
    assert [uf.find(x) for x in range(6)] == list(range(6))
    uf.union(0, 1)
    uf.union(2, 3)
    uf.union(3, 4)
    assert uf.find(0) == uf.find(1) and uf.find(2) == uf.find(4) and uf.find(0) != uf.find(2)
    assert uf.size[uf.find(4)] == 3
    root = uf.union(1, 4)  # union by size: the larger set's root stays
    assert root == uf.find(2) and uf.size[root] == 5
    assert uf.union(0, 4) == root  # already joined
    roots = uf.roots()
    assert roots.dtype == np.int64
    assert (roots[:5] == root).all() and roots[5] == 5


# ---------------------------------------------------------------- hand-made graphs


def test_chain_across_three_images():
    # A0-B2-C1 and A1-B0-C0: two tracks of length 3. The track holding A0 comes first.
    tracks = build_tracks([3, 3, 3], {(0, 1): m([0, 2], [1, 0]), (1, 2): m([2, 1], [0, 0])})
    assert_tracks(tracks, [[0, 1, -1], [1, -1, 0], [1, 0, -1]])


def test_chain_across_four_images():
    # A0-B1-C2-D0 (length 4) and B0-D1 (length 2); the second starts at B0, after A0.
    matches = {(0, 1): m([0, 1]), (1, 2): m([1, 2]), (2, 3): m([2, 0]), (1, 3): m([0, 1])}
    tracks = build_tracks([1, 2, 3, 2], matches)
    assert_tracks(tracks, [[0], [1, 0], [-1, -1, 0], [0, 1]])
    assert track_stats(tracks) == {
        "num_tracks": 2,
        "num_observations": 6,
        "mean_length": 3.0,
        "length_histogram": {2: 1, 4: 1},
    }


def test_triangle_closing_consistently():
    # A0-B0, B0-C0, A0-C0: one track; the closing edge is redundant. A1-C1 is another track.
    matches = {(0, 1): m([0, 0]), (1, 2): m([0, 0]), (0, 2): m([0, 0], [1, 1])}
    tracks = build_tracks([2, 1, 2], matches)
    assert_tracks(tracks, [[0, 1], [0], [0, 1]])
    assert track_stats(tracks)["length_histogram"] == {2: 1, 3: 1}


def test_conflict_in_one_pair_without_scores():
    # B0 is matched by both A0 and A1. Input order: A0-B0 joins {A0, B0}; A1-B0 would put A0 and
    # A1 in one track: refused. Then B0-C0 joins C0. A1 is in no track.
    matches = {(0, 1): m([0, 0], [1, 0]), (1, 2): m([0, 0])}
    assert_tracks(build_tracks([2, 1, 1], matches), [[0, -1], [0], [0]])


def test_conflict_through_another_image_with_scores():
    # A0-B0 (0.9), B0-C0 (0.8), A1-C0 (0.95): A0 and A1 are linked through B0 and C0.
    # By score: A1-C0 joins {A1, C0}; A0-B0 joins {A0, B0}; B0-C0 would merge two sets that both
    # hold an A keypoint: refused. Tracks {A0, B0} (id 0, smallest A0) and {A1, C0} (id 1).
    matches = {(0, 1): m([0, 0]), (1, 2): m([0, 0]), (0, 2): m([1, 0])}
    scores = {(0, 1): [0.9], (1, 2): [0.8], (0, 2): [0.95]}
    assert_tracks(build_tracks([2, 1, 1], matches, scores), [[0, 1], [0], [1]])
    # Without scores: pairs in (i, j) order, (0,1) A0-B0, (0,2) A1-C0, (1,2) B0-C0 refused.
    assert_tracks(build_tracks([2, 1, 1], matches), [[0, 1], [0], [1]])
    # Now B0-C0 is the best edge: B0-C0, then A1-C0 joins A1; A0-B0 is refused, A0 left alone.
    scores = {(0, 1): [0.9], (1, 2): [0.99], (0, 2): [0.95]}
    assert_tracks(build_tracks([2, 1, 1], matches, scores), [[-1, 0], [0], [0]])


def test_empty_inputs_and_images_without_keypoints():
    assert build_tracks([], {}) == []
    assert_tracks(build_tracks([3, 2], {}), [[-1, -1, -1], [-1, -1]])
    empty = {(0, 1): np.zeros((0, 2), np.int64), (1, 2): [], (0, 2): np.zeros((0, 2), np.int32)}
    assert_tracks(build_tracks([2, 0, 1], empty), [[-1, -1], [], [-1]])
    assert_tracks(build_tracks([0, 2, 2], {(1, 2): m([0, 1])}), [[], [0, -1], [-1, 0]])
    tracks = build_tracks([0, 0], {})
    assert_tracks(tracks, [[], []])
    assert track_stats(tracks) == {
        "num_tracks": 0,
        "num_observations": 0,
        "mean_length": 0.0,
        "length_histogram": {},
    }
    assert track_mates(tracks).shape == (2, 0)
    assert_tracks([mate_table(tracks, 0, 1)], [[]])


def test_duplicate_matches_and_reversed_pairs():
    # The same edge twice, and once more given as the reversed pair (1, 0).
    matches = {(0, 1): m([0, 1], [0, 1], [2, 0]), (1, 0): m([1, 0])}
    assert_tracks(build_tracks([3, 2], matches), [[0, -1, 1], [1, 0]])
    # Only a reversed pair: column 0 indexes member 1, column 1 member 0. B2-A0.
    assert_tracks(build_tracks([1, 3], {(1, 0): m([2, 0])}), [[0], [-1, -1, 0]])
    # Reversed pairs keep their scores aligned: (2, 0) C0-A1 (0.95) beats A0-B0 and B0-C0.
    matches = {(0, 1): m([0, 0]), (1, 2): m([0, 0]), (2, 0): m([0, 1])}
    scores = {(0, 1): [0.9], (1, 2): [0.8], (2, 0): [0.95]}
    assert_tracks(build_tracks([2, 1, 1], matches, scores), [[0, 1], [0], [1]])


@pytest.mark.parametrize(
    ("num_keypoints", "matches", "scores", "message"),
    [
        ([2, 2], {(0, 0): m([0, 1])}, None, "match pair (0, 0) is not a pair of distinct members"),
        ([2, 2], {(0, 2): m([0, 1])}, None, "match pair (0, 2) is not a pair of distinct members"),
        ([2, 2], {(0, 1): m([0, 2])}, None, "outside member 1's 2"),
        ([2, 2], {(0, 1): m([-1, 0])}, None, "outside member 0's 2"),
        ([2, 2], {(0, 1): np.zeros((2, 3), int)}, None, "must be (K, 2) integers, got (2, 3)"),
        ([2, 2], {(0, 1): np.zeros((2, 2))}, None, "must be (K, 2) integers"),
        ([2, 2], {(0, 1): m([0, 1])}, {(0, 1): [1, 2]}, "2 scores for 1 matches of pair (0, 1)"),
        ([2, 2], {(0, 1): m([0, 1])}, {}, "no scores for the matches of pair (0, 1)"),
        ([2, -1], {}, None, "negative keypoint count"),
    ],
)
def test_build_tracks_input_errors(num_keypoints, matches, scores, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        build_tracks(num_keypoints, matches, scores)


# ---------------------------------------------------------------- random graphs


def random_group(rng, num_members, num_kpts, num_points, outlier_rate):
    """Matches from ground-truth tracks (points seen by random members), plus random outliers."""
    kp_of_point = np.full((num_members, num_points), -1)
    for k in range(num_members):
        seen = np.flatnonzero(rng.random(num_points) < 0.6)[:num_kpts]
        kp_of_point[k, seen] = rng.permutation(num_kpts)[: len(seen)]
    matches, scores = {}, {}
    for i in range(num_members):
        for j in range(i + 1, num_members):
            both = np.flatnonzero((kp_of_point[i] >= 0) & (kp_of_point[j] >= 0))
            both = both[rng.random(len(both)) < 0.7]  # some true matches are missed
            rows = np.stack([kp_of_point[i, both], kp_of_point[j, both]], 1)
            n_out = rng.binomial(len(rows) + 1, outlier_rate)
            rows = np.concatenate([rows, rng.integers(0, num_kpts, (n_out, 2))])
            key = (i, j) if rng.random() < 0.5 else (j, i)
            matches[key] = rows if key == (i, j) else rows[:, ::-1]
            scores[key] = rng.random(len(rows))
    return [num_kpts] * num_members, matches, scores


def edges_of(num_keypoints, matches):
    offsets = np.concatenate([[0], np.cumsum(num_keypoints)])
    src, dst = [], []
    for (i, j), rows in matches.items():
        src += list(rows[:, 0] + offsets[i])
        dst += list(rows[:, 1] + offsets[j])
    return np.array(src, int), np.array(dst, int), offsets


def test_consistent_matches_give_connected_components():
    # Without outliers no conflict can arise: tracks are the connected components of the match
    # graph (scipy as the reference), singletons excluded, numbered by smallest observation.
    rng = np.random.default_rng(0)
    for _ in range(20):
        nk, matches, scores = random_group(rng, int(rng.integers(2, 6)), 30, 40, 0.0)
        tracks = build_tracks(nk, matches, scores)
        src, dst, offsets = edges_of(nk, matches)
        n = int(offsets[-1])
        graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        sizes = np.bincount(labels)
        expected = np.full(n, -1)
        next_id = 0
        for node in range(n):
            if sizes[labels[node]] >= 2 and expected[node] < 0:
                expected[labels == labels[node]] = next_id
                next_id += 1
        np.testing.assert_array_equal(np.concatenate(tracks), expected)


def members(flat, node):
    """The observations in the set of ``node``: its track, or itself alone."""
    return np.flatnonzero(flat == flat[node]) if flat[node] >= 0 else np.array([node])


def test_conflicting_matches_invariants():
    rng = np.random.default_rng(1)
    refused = 0
    for _ in range(20):
        num_members = int(rng.integers(2, 6))
        nk, matches, scores = random_group(rng, num_members, 25, 40, 0.3)
        tracks = build_tracks(nk, matches, scores)
        flat = np.concatenate(tracks)
        image = np.repeat(np.arange(num_members), nk)
        src, dst, offsets = edges_of(nk, matches)
        num_tracks = flat.max() + 1
        # Ids consecutive from 0, ordered by smallest observation; no track of one.
        first = [np.flatnonzero(flat == t)[0] for t in range(num_tracks)]
        assert first == sorted(first)
        assert (np.bincount(flat[flat >= 0]) >= 2).all()
        # At most one keypoint per image per track.
        for t in range(num_tracks):
            assert len(set(image[flat == t])) == (flat == t).sum()

        # Every track is connected by input edges inside it.
        for t in range(num_tracks):
            nodes = np.flatnonzero(flat == t)
            inside = np.isin(src, nodes) & np.isin(dst, nodes)
            sub = coo_matrix((np.ones(inside.sum()), (src[inside], dst[inside])), (len(flat),) * 2)
            _, labels = connected_components(sub, directed=False)
            assert len(set(labels[nodes])) == 1

        # Every refused edge joins two sets that share an image (sets only grow, so it still
        # does at the end).
        for a, b in zip(src, dst, strict=True):
            if flat[a] >= 0 and flat[a] == flat[b]:
                continue
            refused += 1
            assert set(image[members(flat, a)]) & set(image[members(flat, b)])
    assert refused > 100  # the outliers do cause conflicts


def brute_mate(tracks, i, u, j):
    t = tracks[i][u]
    if t < 0:
        return -1
    for v, tv in enumerate(tracks[j]):
        if tv == t:
            return v
    return -1


def test_mates_equal_brute_force():
    rng = np.random.default_rng(2)
    for _ in range(10):
        num_members = int(rng.integers(2, 5))
        nk, matches, scores = random_group(rng, num_members, 20, 30, 0.2)
        tracks = build_tracks(nk, matches, scores)
        table = track_mates(tracks)
        assert table.shape == (num_members, np.concatenate(tracks).max() + 1)
        for i in range(num_members):
            for j in range(num_members):
                expected = [brute_mate(tracks, i, u, j) for u in range(nk[i])]
                np.testing.assert_array_equal(mate_table(tracks, i, j), expected)
                np.testing.assert_array_equal(mate_table(tracks, i, j, table), expected)
                assert [mate(tracks, i, u, j) for u in range(nk[i])] == expected


def test_track_links_list_every_shared_observation_pair():
    # tracks: 0 = {A0, B1, C0}, 1 = {A2, B0}, 2 = {C1} (alone); B has no keypoint 2 in a track
    tracks = [np.array([0, -1, 1]), np.array([1, 0, -1]), np.array([0, 2])]
    got = [(i, j, u.tolist(), v.tolist()) for i, j, u, v in track_links(tracks)]
    assert got == [(0, 1, [0, 2], [1, 0]), (0, 2, [0], [0]), (1, 2, [1], [0])]
    both = [(i, j, u.tolist(), v.tolist()) for i, j, u, v in track_links(tracks, ordered=True)]
    assert len(both) == 6 and (1, 0, [0, 1], [2, 0]) in both and (2, 0, [0], [0]) in both
    assert list(track_links([np.array([-1]), np.array([-1, -1])])) == []


def test_track_mates_rejects_two_keypoints_in_one_track():
    with pytest.raises(ValueError, match="member 1 has two keypoints in one track"):
        track_mates([np.array([0, -1]), np.array([0, 0])])


def test_group_of_realistic_size_is_fast():
    # 4 members with 1024 keypoints, ~400 matches per pair, 10% outliers.
    import time

    rng = np.random.default_rng(3)
    nk, matches, scores = random_group(rng, 4, 1024, 1400, 0.1)
    start = time.perf_counter()
    tracks = build_tracks(nk, matches, scores)
    table = track_mates(tracks)
    mt = [mate_table(tracks, i, j, table) for i in range(4) for j in range(4)]
    elapsed = time.perf_counter() - start
    stats = track_stats(tracks)
    print(f"{sum(len(v) for v in matches.values())} matches -> {stats} in {elapsed * 1e3:.1f} ms")
    assert stats["num_tracks"] > 500 and len(mt) == 16
    assert elapsed < 2.0


# ---------------------------------------------------------------- tracks.h5


def test_tracks_h5_round_trip(tmp_path):
    path = tmp_path / "tracks.h5"
    assert list_track_groups(path) == []
    t0 = build_tracks([3, 3, 3], {(0, 1): m([0, 2], [1, 0]), (1, 2): m([2, 1], [0, 0])})
    t1 = build_tracks([0, 2], {})
    write_tracks(path, group_key(0), ["a.jpg", "sub/b.jpg", "ç.jpg"], t0)
    write_tracks(path, group_key(1), ["x", "y"], t1)
    assert not (tmp_path / "tracks.h5.tmp").exists()
    assert list_track_groups(path) == ["group_000", "group_001"]
    names, got = read_tracks(path, "group_000")
    assert names == ["a.jpg", "sub/b.jpg", "ç.jpg"]
    assert_tracks(got, [t.tolist() for t in t0])
    names, got = read_tracks(path, "group_001")
    assert names == ["x", "y"]
    assert_tracks(got, [[], [-1, -1]])
    with h5py.File(path, "r") as fd:
        assert fd["group_000"].attrs["num_tracks"] == 2
        assert fd["group_000/track_ids/1"].dtype == np.int64
    # Replacing a group, through an open file.
    with h5py.File(path, "a") as fd:
        write_tracks(fd, group_key(0), ["p", "q"], [np.array([0]), np.array([-1, 0])])
    names, got = read_tracks(path, "group_000")
    assert names == ["p", "q"]
    assert_tracks(got, [[0], [-1, 0]])
    assert list_track_groups(path) == ["group_000", "group_001"]
    with pytest.raises(KeyError, match="image group 'group_007' is not in"):
        read_tracks(path, group_key(7))
    with pytest.raises(ValueError, match="2 member names for 3 track arrays"):
        write_tracks(path, "g", ["a", "b"], t0)
