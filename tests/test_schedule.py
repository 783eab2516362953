import itertools

import numpy as np
import pytest

from groupmatch.pipeline import groupwise_pairs
from groupmatch.schedule import Pass, make_schedule, schedule_stats


def _covered(schedule):
    pairs = [tuple(sorted(p)) for p in schedule.all_pairs()]
    return pairs


def test_hand_made_two_groups():
    # groups {0,1,2} and {3,4}; cross edges 0-3, 1-3, 2-3, 1-4
    groups = [[0, 1, 2], [3, 4]]
    edges = [(0, 1), (1, 2), (0, 3), (3, 1), (2, 3), (1, 4), (3, 4)]
    s = make_schedule(groups, edges)
    assert s.intra == {0: [(0, 1), (1, 2)], 1: [(3, 4)]}
    # group 0 as sources needs targets {3, 4} (2 passes); group 1 as sources needs {0, 1, 2} (3)
    assert s.passes == [Pass(0, (0, 1, 2), 3)]
    assert s.pairwise == [(1, 4)]  # target 4 sees only source 1: a plain pairwise match
    assert schedule_stats(s) == {
        "intra_pairs": 3,
        "passes": 1,
        "pass_pairs": 3,
        "pairwise_pairs": 1,
    }


def test_singleton_group_is_the_target():
    groups = [[0, 1, 2, 3], [4]]
    edges = [(0, 4), (1, 4), (3, 4), (0, 1)]
    s = make_schedule(groups, edges)
    assert s.passes == [Pass(0, (0, 1, 3), 4)]  # source 2 does not see 4: dropped
    assert s.pairwise == []


def test_tie_makes_first_group_the_source():
    s = make_schedule([[0, 1], [2, 3]], [(0, 2), (1, 2), (0, 3), (1, 3)])
    assert s.passes == [Pass(0, (0, 1), 2), Pass(0, (0, 1), 3)]


def test_edge_outside_groups_is_an_error():
    with pytest.raises(ValueError, match=r"images \[5\]"):
        make_schedule([[0, 1]], [(0, 5)])


@pytest.mark.parametrize("seed", range(20))
def test_random_graphs_cover_each_pair_exactly_once(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 25))
    perm = rng.permutation(n).tolist()
    groups, k = [], 0
    while k < n:
        size = int(rng.integers(1, 5))
        groups.append(perm[k : k + size])
        k += size
    edges = [(i, j) for i, j in itertools.combinations(range(n), 2) if rng.random() < 0.4]
    s = make_schedule(groups, edges + [(j, i) for i, j in edges[:3]])  # duplicates, reversed
    covered = _covered(s)
    assert sorted(covered) == sorted(set(covered))  # none twice
    assert set(covered) == set(edges)  # every co-visible pair
    for p in s.passes:
        assert len(p.sources) >= 2
        assert all(tuple(sorted((x, p.target))) in set(edges) for x in p.sources)
        assert p.target not in groups[p.group]


def test_pass_edges_leave_the_other_pairs_between_groups_to_pairwise():
    """Groups {0,1,2} and {3,4}: of the cross edges 0-3, 1-3, 2-3, 1-4 only 0-3 and 2-3 may be
    in a pass; 1-3 and 1-4 go pairwise, inside-group pairs stay with connecting."""
    groups = [[0, 1, 2], [3, 4]]
    edges = [(0, 1), (1, 2), (0, 3), (3, 1), (2, 3), (1, 4), (3, 4)]
    s = make_schedule(groups, edges, pass_edges=[(3, 0), (2, 3), (0, 1)])
    assert s.intra == {0: [(0, 1), (1, 2)], 1: [(3, 4)]}
    assert s.passes == [Pass(0, (0, 2), 3)]
    assert sorted(s.pairwise) == [(1, 3), (1, 4)]
    # with one pass edge left a target, the pass is a pairwise match
    s = make_schedule(groups, edges, pass_edges=[(0, 3)])
    assert s.passes == [] and sorted(s.pairwise) == [(0, 3), (1, 3), (1, 4), (2, 3)]
    # a pass edge that is not an edge is not matched
    s = make_schedule(groups, edges, pass_edges=[(0, 3), (2, 3), (0, 4), (2, 4)])
    assert s.passes == [Pass(0, (0, 2), 3)] and sorted(s.pairwise) == [(1, 3), (1, 4)]


@pytest.mark.parametrize("seed", range(10))
def test_random_pass_edges_still_cover_each_pair_exactly_once(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 25))
    perm = rng.permutation(n).tolist()
    groups = [perm[k : k + 4] for k in range(0, n, 4)]
    edges = [(i, j) for i, j in itertools.combinations(range(n), 2) if rng.random() < 0.5]
    allowed = {e for e in edges if rng.random() < 0.5}
    s = make_schedule(groups, edges, pass_edges=[(j, i) for i, j in allowed])  # reversed
    covered = _covered(s)
    assert sorted(covered) == sorted(set(covered)) and set(covered) == set(edges)
    assert all(tuple(sorted(p)) in allowed for q in s.passes for p in q.pairs)
    assert make_schedule(groups, edges, pass_edges=edges) == make_schedule(groups, edges)


def test_covisible_edges_keep_the_pairs_the_estimate_gives_enough_either_way():
    from groupmatch.schedule import covisible_edges

    overlap = np.array([[1.0, 0.3, 0.0], [0.05, 1.0, 0.1], [0.0, 0.02, 1.0]])
    edges = [(0, 1), (1, 2), (0, 2), (2, 1)]
    assert covisible_edges(edges, overlap, 0.1) == [(0, 1), (1, 2), (2, 1)]
    assert covisible_edges(edges, overlap, 0.2) == [(0, 1)]
    assert covisible_edges(edges, overlap, 0.0) == edges
    # and at most max_overlap: (0, 1)'s 0.3 is over 0.25
    assert covisible_edges(edges, overlap, 0.1, 0.25) == [(1, 2), (2, 1)]
    assert covisible_edges(edges, overlap, 0.0, 0.3) == edges
    assert covisible_edges(edges, overlap, 0.0, 0.05) == [(0, 2)]


def test_groupwise_pairs_keep_the_runs_order_and_directions():
    """What verification gets from a groupwise run: every member pair of each group (co-visible
    or not), then each pass's (source, target) pairs, sources later in name order than their
    target included, then the pairwise rest."""
    names = ["a", "b", "c", "d", "e"]
    groups = [["a"], ["b", "c", "d"], ["e"]]
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (0, 4)]  # b-d and c-d are not edges
    schedule = make_schedule([[0], [1, 2, 3], [4]], edges)
    assert schedule.passes == [Pass(1, (1, 2, 3), 0)]  # the larger side as sources
    assert groupwise_pairs(groups, schedule, names) == [
        ("b", "c"),
        ("b", "d"),
        ("c", "d"),
        ("b", "a"),
        ("c", "a"),
        ("d", "a"),
        ("a", "e"),
    ]
