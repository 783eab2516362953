"""Algorithm 1 (image grouping): hand-worked cases, properties on random matrices, input checks."""

from __future__ import annotations

import json
import logging
import math
import re
import warnings
from collections import Counter

import numpy as np
import pytest

from groupmatch.errors import GroupmatchError
from groupmatch.grouping import (
    build_graph,
    default_params,
    group_images,
    group_images_with_scores,
    read_groups,
    run,
    summarize_groups,
    validate_overlap,
    validate_params,
    write_groups,
)


def sym(n: int, edges: dict[tuple[int, int], float]) -> np.ndarray:
    o = np.zeros((n, n))
    for (i, j), w in edges.items():
        o[i, j] = o[j, i] = w
    np.fill_diagonal(o, 1.0)
    return o


def clique(n: int, w: float) -> np.ndarray:
    return sym(n, {(i, j): w for i in range(n) for j in range(i + 1, n)})


def assert_scores(scores, expected):
    assert len(scores) == len(expected)
    for got, exp in zip(scores, expected, strict=True):
        assert math.isnan(got[0]) and math.isnan(exp[0])
        np.testing.assert_allclose(got[1:], exp[1:], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- hand-worked cases


@pytest.mark.parametrize("norm", ["group", "degree"])
def test_isolated_images_are_groups_of_one(norm):
    # No edge at all: every degree and strength is 0, so seeds come by index, and no candidate.
    o = np.eye(3) * 0.9
    o[0, 1] = o[1, 0] = 0.1  # exactly min_overlap: not an edge (strictly above)
    assert group_images(o, score_norm=norm) == [[0], [1], [2]]


def test_clique_group_norm_fills_up_to_max_size():
    # K5, all weights 0.5: all degrees 4, all strengths 2 -> seed 0. Every candidate scores 0.5
    # (mean of its weights to members), so the smallest index wins: 1, 2, 3; max_size 4 stops the
    # group, and 4 is left alone.
    groups, scores = group_images_with_scores(clique(5, 0.5), score_norm="group")
    assert groups == [[0, 1, 2, 3], [4]]
    assert_scores(scores, [[math.nan, 0.5, 0.5, 0.5], [math.nan]])
    # With max_size 2 the same clique pairs up by index.
    assert group_images(clique(5, 0.5), max_size=2) == [[0, 1], [2, 3], [4]]
    assert group_images(clique(5, 0.5), max_size=1) == [[0], [1], [2], [3], [4]]


def test_clique_degree_norm_never_grows():
    # As printed: a first candidate scores 0.5 / d(v) = 0.5 / 4 = 0.125 < 0.3: groups of one.
    assert group_images(clique(5, 0.5), score_norm="degree") == [[0], [1], [2], [3], [4]]
    # Even the strongest allowed first edge, just below theta_max, fails once d(v) >= 3.
    assert group_images(clique(4, 0.69), score_norm="degree") == [[0], [1], [2], [3]]
    # A pair (degree 1) does group: 0.5 / 1 = 0.5.
    assert group_images(clique(2, 0.5), score_norm="degree") == [[0, 1]]


def test_chain_group_norm_rejects_candidate_above_theta_max():
    # Chain 0-1-2-3-4 with weights 0.5, 0.8, 0.4, 0.5. Degrees 1,2,2,2,1; strengths of the
    # degree-2 nodes: 1 -> 1.3, 2 -> 1.2, 3 -> 0.9, so the seed is 1.
    # Candidates of {1}: 0 scores 0.5, 2 scores 0.8 >= theta_max (rejected) -> add 0.
    # Candidates of {1, 0}: 2 still 0.8 -> none, stop. Next seed: 2 (degree 2, strength 1.2).
    # Candidates of {2}: 3 scores 0.4 -> add; then 4 has an edge to 3 but not to 2: with
    # require_covisible (default) it is no candidate, and stays alone; without, it scores 0.5.
    o = sym(5, {(0, 1): 0.5, (1, 2): 0.8, (2, 3): 0.4, (3, 4): 0.5})
    groups, scores = group_images_with_scores(o, score_norm="group")
    assert groups == [[1, 0], [2, 3], [4]]
    assert_scores(scores, [[math.nan, 0.5], [math.nan, 0.4], [math.nan]])
    groups, scores = group_images_with_scores(o, score_norm="group", require_covisible=False)
    assert groups == [[1, 0], [2, 3, 4]]
    assert_scores(scores, [[math.nan, 0.5], [math.nan, 0.4, 0.5]])


def test_chain_degree_norm():
    # Same chain, scores divided by the degree. Seed 1. Candidates: 0 -> 0.5 / 1 = 0.5,
    # 2 -> 0.8 / 2 = 0.4: add 0. Then 2 -> 0.4: add 2. Then 3 -> 0.4 / 2 = 0.2: stop.
    # Next seed 3 (degree 2) over 4 (degree 1); 4 scores 0.5 / 1 = 0.5: add.
    # With require_covisible (default) 2 is no candidate of {1, 0} (no edge to 0); seed 2 then
    # stays alone (3 scores 0.4 / 2 = 0.2).
    o = sym(5, {(0, 1): 0.5, (1, 2): 0.8, (2, 3): 0.4, (3, 4): 0.5})
    assert group_images(o, score_norm="degree") == [[1, 0], [2], [3, 4]]
    groups, scores = group_images_with_scores(o, score_norm="degree", require_covisible=False)
    assert groups == [[1, 0, 2], [3, 4]]
    assert_scores(scores, [[math.nan, 0.5, 0.4], [math.nan, 0.5]])


def test_score_is_recomputed_as_the_group_grows():
    # Triangle w01 = 0.5, w02 = 0.8, w12 = 0.4; strengths 1.3, 0.9, 1.2 -> seed 0.
    # group norm: 1 -> 0.5, 2 -> 0.8 (too high): add 1; now 2 -> (0.8 + 0.4) / 2 = 0.6: add.
    # degree norm (all degrees 2): 1 -> 0.25 (too low), 2 -> 0.4: add 2;
    #   now 1 -> (0.5 + 0.4) / 2 = 0.45: add.
    o = sym(3, {(0, 1): 0.5, (0, 2): 0.8, (1, 2): 0.4})
    groups, scores = group_images_with_scores(o, score_norm="group")
    assert groups == [[0, 1, 2]]
    assert_scores(scores, [[math.nan, 0.5, 0.6]])
    groups, scores = group_images_with_scores(o, score_norm="degree")
    assert groups == [[0, 2, 1]]
    assert_scores(scores, [[math.nan, 0.4, 0.45]])


def test_seed_ties_by_strength_then_index():
    # Two triangles, all degrees 2: {0,1,2} with weights 0.5 (strength 1.0) and {3,4,5} with
    # weights 0.6 (strength 1.2): the stronger one is seeded first, at its smallest index.
    edges = {(0, 1): 0.5, (0, 2): 0.5, (1, 2): 0.5, (3, 4): 0.6, (3, 5): 0.6, (4, 5): 0.6}
    assert group_images(sym(6, edges)) == [[3, 4, 5], [0, 1, 2]]
    # Two identical pairs: index order.
    assert group_images(sym(4, {(0, 1): 0.5, (2, 3): 0.5})) == [[0, 1], [2, 3]]
    # Degree beats strength: star centre 0 (degree 3, weights 0.2, strength 0.6) is seeded before
    # the pair 4-5 (degree 1, strength 0.65); its leaves score 0.2 < theta_min, so it stays alone.
    # Then the degree-1 nodes by strength: 4 (0.65) takes 5; the leaves 1, 2, 3 (0.2) by index.
    o = sym(6, {(0, 1): 0.2, (0, 2): 0.2, (0, 3): 0.2, (4, 5): 0.65})
    assert group_images(o) == [[0], [4, 5], [1], [2], [3]]


def test_candidate_ties_by_index():
    # Star: 0 joined to 1, 2, 3 with 0.5. Seed 0 (degree 3); all candidates 0.5 -> 1 first.
    o = sym(4, {(0, 1): 0.5, (0, 2): 0.5, (0, 3): 0.5})
    assert group_images(o, max_size=2, require_covisible=False) == [[0, 1], [2], [3]]
    assert group_images(o, max_size=3, require_covisible=False) == [[0, 1, 2], [3]]
    # the leaves see the centre only, not each other: no group of three with require_covisible
    assert group_images(o, max_size=3) == [[0, 1], [2], [3]]


def test_thresholds_are_strict():
    # A score equal to theta_min or theta_max is not a candidate. Seed 0 (degree 2) stays alone,
    # then 2 (strength 0.7) before 1 (0.3).
    o = sym(3, {(0, 1): 0.3, (0, 2): 0.7})
    assert group_images(o) == [[0], [2], [1]]
    assert group_images(o, theta_min=0.29) == [[0, 1], [2]]
    assert group_images(o, theta_max=0.71) == [[0, 2], [1]]


def test_asymmetric_input_read_as_max():
    o = np.zeros((3, 3))
    o[0, 1] = 0.5  # O[1, 0] = 0: read as 0.5
    o[2, 1] = 0.05
    o[1, 2] = 0.4
    groups, scores = group_images_with_scores(o, require_covisible=False)
    # Degrees 1, 2, 1; seed 1: candidates 0 -> 0.5, 2 -> 0.4: add 0, then 2 (no edge to 0, so
    # only without require_covisible).
    assert group_images(o) == [[1, 0], [2]]
    assert groups == [[1, 0, 2]]
    assert_scores(scores, [[math.nan, 0.5, 0.4]])


def test_empty_matrix():
    assert group_images(np.zeros((0, 0))) == []


def test_build_graph():
    o = sym(4, {(0, 1): 0.5, (1, 2): 0.1, (2, 3): 0.11})
    g = build_graph(o, 0.1)
    assert sorted(g.nodes) == [0, 1, 2, 3]
    assert sorted(g.edges) == [(0, 1), (2, 3)]  # 0.1 is not above 0.1; no self loops
    assert g[0][1]["weight"] == 0.5 and g[2][3]["weight"] == 0.11


# ---------------------------------------------------------------- properties


def reference_grouping(o, theta_min, theta_max, max_size, min_overlap, norm, require=True):
    """Algorithm 1 written the slow, literal way, recomputing everything at each step."""
    o = np.maximum(o, o.T).astype(np.float64)
    np.fill_diagonal(o, 0)
    adj = o > min_overlap
    n = len(o)
    deg = adj.sum(1)
    strength = (o * adj).sum(1)
    unassigned = set(range(n))
    groups = []
    while unassigned:
        seed = min(unassigned, key=lambda v: (-deg[v], -strength[v], v))
        group = [seed]
        unassigned.remove(seed)
        while len(group) < max_size:
            cands = []
            for v in sorted(unassigned):
                nb = [u for u in group if adj[v, u]]
                if not nb or (require and len(nb) < len(group)):
                    continue
                # Same summation order as members were added.
                total = 0.0
                for u in nb:
                    total += o[v, u]
                score = total / (deg[v] if norm == "degree" else len(nb))
                if theta_min < score < theta_max:
                    cands.append((-score, v))
            if not cands:
                break
            v = min(cands)[1]
            group.append(v)
            unassigned.remove(v)
        groups.append(group)
    return groups


def random_overlap(rng, n):
    o = rng.uniform(0, 1, (n, n)) * (rng.uniform(0, 1, (n, n)) < rng.uniform(0.1, 0.9))
    o = np.round(o, 2)  # coarse values make exact ties frequent
    return np.maximum(o, o.T)


@pytest.mark.parametrize("require", [True, False], ids=["covisible", "any"])
@pytest.mark.parametrize("norm", ["group", "degree"])
def test_random_matrices_properties_and_reference(norm, require):
    rng = np.random.default_rng(1234)
    sizes = Counter()
    for _ in range(150):
        n = int(rng.integers(1, 25))
        o = random_overlap(rng, n)
        theta_min = float(rng.choice([0.0, 0.1, 0.2, 0.3]))
        theta_max = float(rng.choice([0.5, 0.7, 1.0]))
        max_size = int(rng.integers(1, 7))
        min_overlap = float(rng.choice([0.0, 0.1, 0.3]))
        groups, scores = group_images_with_scores(
            o, theta_min, theta_max, max_size, min_overlap, norm, require
        )
        # A partition of all images, no group too large.
        flat = [v for g in groups for v in g]
        assert sorted(flat) == list(range(n))
        assert all(1 <= len(g) <= max_size for g in groups)
        # Every added member's score, recomputed from the members before it, is the recorded one
        # and lies strictly inside the bounds.
        deg = (o > min_overlap).sum(1) - (np.diag(o) > min_overlap)
        for g, s in zip(groups, scores, strict=True):
            assert math.isnan(s[0])
            for k in range(1, len(g)):
                nb = [u for u in g[:k] if o[g[k], u] > min_overlap]
                assert nb, "a member must have an edge to an earlier member"
                if require:
                    assert len(nb) == k, "a member must have an edge to every earlier member"
                norm_v = deg[g[k]] if norm == "degree" else len(nb)
                assert s[k] == pytest.approx(sum(o[g[k], u] for u in nb) / norm_v, abs=1e-12)
                assert theta_min < s[k] < theta_max
        assert groups == reference_grouping(
            o, theta_min, theta_max, max_size, min_overlap, norm, require
        )
        sizes.update(len(g) for g in groups)
    assert max(sizes) > 1  # the random cases do exercise growing groups


def chain_overlap(n: int = 40, seed: int = 0) -> np.ndarray:
    """Images along a path: overlap 0.65 at distance 1, halving with each step, plus noise."""
    rng = np.random.default_rng(seed)
    k = np.abs(np.subtract.outer(np.arange(n), np.arange(n)))
    o = 0.65 * 0.5 ** (k - 1.0) + rng.uniform(-0.03, 0.03, (n, n))
    o = np.clip((o + o.T) / 2, 0, 1)
    np.fill_diagonal(o, 1.0)
    return o


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_finding_degree_norm_gives_groups_of_one(seed):
    o = chain_overlap(seed=seed)
    g = build_graph(o, default_params["min_overlap"])
    mean_degree = 2 * g.number_of_edges() / g.number_of_nodes()
    assert 5.0 <= mean_degree <= 7.0
    degree_groups = group_images(o, score_norm="degree")
    group_groups = group_images(o, score_norm="group")
    print(
        f"seed {seed} mean degree {mean_degree:.2f}: degree norm {summarize_groups(degree_groups)}"
        f" | group norm {summarize_groups(group_groups)}"
    )
    # As printed, nothing ever groups.
    assert sorted(degree_groups) == [[v] for v in range(40)]
    # With the group norm, images gather in groups of 2..max_size; few are left alone.
    sizes = [len(gr) for gr in group_groups]
    assert max(sizes) == default_params["max_size"]
    assert sum(s for s in sizes if s >= 2) >= 0.9 * 40
    assert sizes.count(1) <= 4


# ---------------------------------------------------------------- input checks


@pytest.mark.parametrize(
    ("overlap", "message"),
    [
        (np.zeros(4), "must be 2-D and square (N, N), got shape (4,)"),
        (np.zeros((2, 3)), "must be 2-D and square (N, N), got shape (2, 3)"),
        (np.zeros((2, 2, 2)), "must be 2-D and square"),
        (np.zeros((0, 0)), "is empty"),
        (np.array([["a", "b"], ["c", "d"]]), "must be numeric, got dtype <U1"),
        (np.array([[0, np.nan], [np.nan, 0]]), "NaN or inf (first at [0, 1])"),
        (np.array([[0, np.inf], [np.inf, 0]]), "NaN or inf"),
        (np.array([[0, -0.2], [-0.2, 0]]), "must be in [0, 1], got -0.2 at [0, 1]"),
        (np.array([[0, 1.5], [1.5, 0]]), "must be in [0, 1], got 1.5 at [0, 1]"),
        (np.array([[0, 0.5], [0.4, 0]]), "is not symmetric (|O[0,1] - O[1,0]| = 0.1 > 0.001)"),
    ],
)
def test_validate_overlap_errors(overlap, message):
    with pytest.raises(GroupmatchError, match=re.escape(message)) as info:
        validate_overlap(overlap, source="o.npy")
    assert str(info.value).startswith("o.npy: ")
    assert "\n" not in str(info.value) and info.value.exit_code == 2


def test_validate_overlap_names_and_symmetrize():
    o = np.array([[7.0, 0.5], [0.5, np.nan]])  # the diagonal is ignored, whatever it holds
    out = validate_overlap(o, ["a", "b"], "o.npy")
    np.testing.assert_array_equal(out, [[0, 0.5], [0.5, 0]])
    with pytest.raises(GroupmatchError, match=re.escape("o.npy: 3 image names for a 2x2")):
        validate_overlap(o, ["a", "b", "c"], "o.npy")
    with pytest.raises(GroupmatchError, match=re.escape("o.npy: image name 'a' appears more")):
        validate_overlap(o, ["a", "a"], "o.npy")
    # Small asymmetry: a warning and the mean.
    o = np.array([[0, 0.5], [0.5005, 0]])
    # through the tool's logger ("groupmatch"), not Python's warnings
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("groupmatch").addHandler(handler)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = validate_overlap(o, source="o.npy")
    finally:
        logging.getLogger("groupmatch").removeHandler(handler)
    np.testing.assert_allclose(out, [[0, 0.50025], [0.50025, 0]])
    [record] = records
    assert record.levelno == logging.WARNING and record.name.startswith("groupmatch")
    assert record.getMessage() == (
        "o.npy: the overlap matrix is slightly asymmetric (max diff 0.0005); using (O + O.T) / 2"
    )
    # Asymmetric by nature: explicit modes.
    o = np.array([[0, 0.2], [0.6, 0]])
    np.testing.assert_allclose(validate_overlap(o, symmetrize="mean"), [[0, 0.4], [0.4, 0]])
    np.testing.assert_allclose(validate_overlap(o, symmetrize="max"), [[0, 0.6], [0.6, 0]])
    with pytest.raises(ValueError, match="symmetrize"):
        validate_overlap(o, symmetrize="min")
    # Integers and booleans are accepted as numbers.
    assert validate_overlap(np.eye(2, dtype=int)).dtype == np.float64


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"theta_min": 0.7, "theta_max": 0.3}, "theta_min (0.7) must be smaller than theta_max"),
        ({"theta_min": 0.5, "theta_max": 0.5}, "theta_min (0.5) must be smaller"),
        ({"theta_min": -0.1}, "theta_min must be a number in [0, 1], got -0.1"),
        ({"theta_max": 1.2}, "theta_max must be a number in [0, 1], got 1.2"),
        ({"min_overlap": float("nan")}, "min_overlap must be a number in [0, 1], got nan"),
        ({"min_overlap": "0.1"}, "min_overlap must be a number in [0, 1], got '0.1'"),
        ({"max_size": 0}, "max_size must be an integer >= 1, got 0"),
        ({"max_size": 2.5}, "max_size must be an integer >= 1, got 2.5"),
        ({"max_size": True}, "max_size must be an integer >= 1, got True"),
        ({"score_norm": "mean"}, "score_norm must be one of degree, group, got 'mean'"),
    ],
)
def test_validate_params_errors(kwargs, message):
    with pytest.raises(GroupmatchError, match=re.escape(message)):
        validate_params(**kwargs)
    with pytest.raises(GroupmatchError, match=re.escape(message)):
        group_images(clique(3, 0.5), **kwargs)


def test_validate_params_accepts_defaults():
    validate_params()
    validate_params(0.0, 1.0, 1, 0.0, "degree")


# ---------------------------------------------------------------- files and run


def test_summarize_groups():
    assert summarize_groups([[0, 1], [2], [3, 4], [5, 6, 7]]) == (
        "4 groups of 8 images; sizes (size:count) 1:1 2:2 3:1"
    )
    assert summarize_groups([]) == "0 groups of 0 images; sizes (size:count) -"
    assert summarize_groups([["a"]]) == "1 group of 1 image; sizes (size:count) 1:1"
    assert summarize_groups([["a", "b"]]) == "1 group of 2 images; sizes (size:count) 2:1"
    assert summarize_groups([["a"], ["b"]]) == "2 groups of 2 images; sizes (size:count) 1:2"


def test_run_writes_groups_json(tmp_path):
    o = sym(5, {(0, 1): 0.5, (1, 2): 0.8, (2, 3): 0.4, (3, 4): 0.5})
    np.save(tmp_path / "o.npy", o)
    (tmp_path / "images.txt").write_text("a.jpg\nb.jpg\n\n  c.jpg \nd/e.jpg\nf.jpg\n")
    out = run(tmp_path / "o.npy", tmp_path / "images.txt", tmp_path / "groups.json")
    assert out == tmp_path / "groups.json"
    groups, params = read_groups(out)
    assert groups == [["b.jpg", "a.jpg"], ["c.jpg", "d/e.jpg"], ["f.jpg"]]  # see the chain case
    assert params == default_params
    assert not (tmp_path / "groups.json.tmp").exists()
    # Default names and explicit parameters, overwriting the file.
    run(tmp_path / "o.npy", None, out, score_norm="degree", max_size=2)
    groups, params = read_groups(out)
    assert groups == [["1", "0"], ["2"], ["3", "4"]]
    assert params["score_norm"] == "degree" and params["max_size"] == 2
    assert json.loads(out.read_text())["groups"] == groups


def test_run_input_errors(tmp_path):
    out = tmp_path / "groups.json"
    with pytest.raises(GroupmatchError, match=re.escape(f"overlap file {tmp_path / 'x.npy'} does")):
        run(tmp_path / "x.npy", None, out)
    (tmp_path / "bad.npy").write_bytes(b"not an npy file")
    with pytest.raises(GroupmatchError, match=r"overlap file .*bad\.npy cannot be read as a \.npy"):
        run(tmp_path / "bad.npy", None, out)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(GroupmatchError, match=r"obj\.npy holds Python objects, not real numbers"):
        run(tmp_path / "obj.npy", None, out)
    np.savez(tmp_path / "arc.npz", o=np.eye(2))
    (tmp_path / "arc.npz").rename(tmp_path / "arc.npy")
    with pytest.raises(GroupmatchError, match=r"arc\.npy is not a single \.npy array"):
        run(tmp_path / "arc.npy", None, out)
    np.save(tmp_path / "o.npy", clique(3, 0.5))
    with pytest.raises(GroupmatchError, match=r"names file .*names\.txt does not exist"):
        run(tmp_path / "o.npy", tmp_path / "names.txt", out)
    (tmp_path / "names.txt").write_text("a\nb\n")
    with pytest.raises(GroupmatchError, match=r"o\.npy: 2 image names for a 3x3"):
        run(tmp_path / "o.npy", tmp_path / "names.txt", out)
    asym = clique(3, 0.5)
    asym[0, 1] = 0.6
    np.save(tmp_path / "a.npy", asym)
    with pytest.raises(GroupmatchError, match=r"a\.npy: the overlap matrix is not symmetric"):
        run(tmp_path / "a.npy", None, out)
    run(tmp_path / "a.npy", None, out, symmetrize="max")  # explicit: accepted
    with pytest.raises(GroupmatchError, match="theta_min"):
        run(tmp_path / "o.npy", None, out, theta_min=0.9)
    with pytest.raises(TypeError, match="unknown grouping parameters"):
        run(tmp_path / "o.npy", None, out, theta=0.9)


def test_read_groups_errors(tmp_path):
    with pytest.raises(GroupmatchError, match="does not exist"):
        read_groups(tmp_path / "none.json")
    p = tmp_path / "g.json"
    p.write_text("{not json")
    with pytest.raises(GroupmatchError, match="cannot be read"):
        read_groups(p)
    for bad in ([["a"]], {"groups": [["a", 1]]}, {"groups": "a"}, {"groups": [], "params": 3}):
        p.write_text(json.dumps(bad))
        with pytest.raises(GroupmatchError, match="is malformed"):
            read_groups(p)
    write_groups(p, [["a", "b"], ["b"]], {})
    with pytest.raises(GroupmatchError, match="image 'b' is in more than one group"):
        read_groups(p)
