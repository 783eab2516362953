"""The overlap stage: retrieval shortlist, geometric check and co-visibility estimate."""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from scipy.stats import spearmanr

from groupmatch import retrieval
from groupmatch.io import list_feature_names, read_pairs, write_features


def _unit2d(degrees: list[float]) -> np.ndarray:
    a = np.deg2rad(np.asarray(degrees, np.float64))
    return np.stack([np.cos(a), np.sin(a)], -1).astype(np.float32)


def test_shortlist_hand_made():
    descs = _unit2d([0, 10, 30, 100, 105, 200])
    assert retrieval.shortlist(descs, 1) == [(0, 1), (1, 2), (3, 4), (4, 5)]
    assert retrieval.shortlist(descs, 2) == [
        (0, 1), (0, 2), (1, 2), (2, 3), (2, 4), (3, 4), (3, 5), (4, 5),
    ]  # fmt: skip
    every = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    assert retrieval.shortlist(descs, 5) == every
    assert retrieval.shortlist(descs, 9) == every
    assert retrieval.shortlist(descs, 0) == []
    # ties go to the lower index: 1 and 2 are identical, so the nearest of 0 and of 3 is 1
    assert retrieval.shortlist(_unit2d([0, 20, 20, 90]), 1) == [(0, 1), (1, 2), (1, 3)]


def test_shortlist_grows_linearly():
    rng = np.random.default_rng(0)
    k = 10
    counts = []
    for n in (200, 800):
        descs = rng.normal(size=(n, 32)).astype(np.float32)
        descs /= np.linalg.norm(descs, axis=1, keepdims=True)
        pairs = retrieval.shortlist(descs, k)
        # the union of N top-k lists: between N*k/2 (all mutual) and N*k (none mutual) pairs
        assert n * k / 2 <= len(pairs) <= n * k
        assert pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
        sim = descs @ descs.T
        np.fill_diagonal(sim, -np.inf)
        top = np.argsort(-sim, axis=1)[:, :k]
        expected = {(min(i, j), max(i, j)) for i in range(n) for j in top[i]}
        assert set(pairs) == expected
        assert retrieval.shortlist(descs, k, block_size=37) == pairs
        counts.append(len(pairs))
    assert 3.5 < counts[1] / counts[0] < 4.5  # 4x the images, about 4x the pairs


def test_pairs_from_overlap_exact():
    names = ["a.png", "b.png", "c.png", "d.png"]
    overlap = np.array(
        [
            [1.0, 0.30, 0.00, 0.04],
            [0.02, 1.0, 0.06, 0.00],
            [0.00, 0.00, 1.0, 0.00],
            [0.05, 0.00, 0.70, 1.0],
        ],
        np.float32,
    )
    assert retrieval.pairs_from_overlap(overlap, names, 0.05) == [
        ("a.png", "b.png"),
        ("a.png", "d.png"),
        ("b.png", "c.png"),
        ("c.png", "d.png"),
    ]
    assert retrieval.pairs_from_overlap(overlap, names, 0.1) == [
        ("a.png", "b.png"),
        ("c.png", "d.png"),
    ]
    with pytest.raises(ValueError, match="does not match 3 names"):
        retrieval.pairs_from_overlap(overlap, names[:3])
    assert retrieval.exhaustive_pairs(names[:3]) == [
        ("a.png", "b.png"),
        ("a.png", "c.png"),
        ("b.png", "c.png"),
    ]


def test_kmeans_recovers_clusters_and_is_seeded():
    rng = np.random.default_rng(1)
    true = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], np.float32)
    x = np.concatenate([c + rng.normal(scale=0.3, size=(50, 2)) for c in true]).astype(np.float32)
    centres = retrieval.kmeans(x, 4, 20, seed=0)
    order = np.lexsort(np.round(centres).T)  # by y, then x: as ``true``
    np.testing.assert_allclose(centres[order], true, atol=0.2)
    np.testing.assert_array_equal(centres, retrieval.kmeans(x, 4, 20, seed=0))


def test_vlad_is_normalised_and_separates_images():
    rng = np.random.default_rng(2)
    centres = rng.normal(size=(4, 8)).astype(np.float32)
    shift = rng.normal(scale=0.3, size=(4, 8)).astype(np.float32)  # a per-cluster offset

    def image(clusters: list[int]) -> np.ndarray:
        noise = rng.normal(scale=0.05, size=(20 * len(clusters), 8)).astype(np.float32)
        return (centres + shift)[clusters].repeat(20, 0) + noise

    a, a2, b = image([0, 1]), image([0, 1]), image([2, 3])
    va, va2, vb = (retrieval.vlad(x, centres) for x in (a, a2, b))
    assert va.shape == (32,) and np.isclose(np.linalg.norm(va), 1)
    np.testing.assert_allclose(retrieval.vlad(a[::-1], centres), va, atol=1e-6)
    assert va @ va2 > 0.9  # same offsets, other noise
    assert abs(va @ vb) < 1e-6  # disjoint clusters: orthogonal
    assert not retrieval.vlad(np.zeros((0, 8), np.float32), centres).any()


def test_mutual_nn_and_coverage():
    d0 = _unit2d([0, 90, 180, 45])
    d1 = _unit2d([2, 92, 44])  # 0->0, 1->1, 3->2 mutual; 180 is nearest to 92 but not mutual
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, d1), [[0, 0], [1, 1], [3, 2]])
    assert len(retrieval.mutual_nn(d0, d1, ratio=0.1)) == 3  # all are 10x closer than 2nd best
    # 22.5 is as near to 0 as to 45: mutual with 0, but ambiguous; 200 -> 180 is clear
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, _unit2d([22.5, 200])), [[0, 0], [2, 1]])
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, _unit2d([22.5, 200]), 0.9), [[2, 1]])
    # a 4x4 grid over 400x400 px (cells of 100 px); keypoints in 3 cells, inliers in 2 of them
    kpts = np.array([[10, 10], [20, 20], [150, 10], [390, 390], [395, 399]], np.float32)
    size = np.array([400, 400])
    assert retrieval.coverage(kpts, np.array([0, 3]), size, 4) == pytest.approx(4 / 5)
    assert retrieval.coverage(kpts, np.array([2]), size, 4) == pytest.approx(1 / 5)
    assert retrieval.coverage(kpts, np.array([], np.int64), size, 4) == 0.0


def test_unknown_option():
    with pytest.raises(ValueError, match="unknown retrieval options: \\['topk'\\]"):
        retrieval.estimate_overlap(Path("x.h5"), [], {"topk": 3})


# --- on synthetic scenes with ground-truth co-visibility --------------------------------------

SYNTH_IMAGES = 20  # 24 views take 1.3x as long; the numbers for 24 are in the report
SYNTH_SIZE = (320, 240)
FEATURES_CONF = {"type": "sift", "max_keypoints": 1024, "resize_max": 1024}


@pytest.fixture(scope="module", params=[0, 1, 2], ids=lambda s: f"seed{s}")
def occluded_scene(request, tmp_path_factory) -> tuple[Path, list[str], np.ndarray]:
    """Rendered and SIFT-extracted once per seed for the module (the slowest part)."""
    from groupmatch.features import extract
    from groupmatch.synthetic import synthesize

    root = tmp_path_factory.mktemp(f"occluded{request.param}")
    synthesize(
        root, num_images=SYNTH_IMAGES, seed=request.param, preset="occluded", size=SYNTH_SIZE
    )
    features = root / "features.h5"
    extract(root / "images", features, FEATURES_CONF, progress=False)
    names = list_feature_names(features)
    truth = np.load(root / "gt" / "overlap.npy")
    assert truth.shape == (len(names), len(names)) == (SYNTH_IMAGES, SYNTH_IMAGES)
    return features, names, truth


def _evaluate(estimate: np.ndarray, truth: np.ndarray, names: list[str]) -> dict[str, float]:
    """On the pairs the pipeline will match (default ``min_overlap``): recall of the pairs with
    max(O[i, j], O[j, i]) >= 0.1 / 0.2, precision (share of kept pairs with that >= 0.1 / 0.05),
    the share of all pairs kept; Spearman rho over pairs with a true overlap."""
    n = len(names)
    iu = np.triu_indices(n, 1)
    true_sym = np.maximum(truth, truth.T)[iu]
    est_sym = np.maximum(estimate, estimate.T)[iu]
    kept = retrieval.pairs_from_overlap(estimate, names, retrieval.default_conf["min_overlap"])
    index = {name: i for i, name in enumerate(names)}
    kept_mask = np.zeros((n, n), bool)
    for a, b in kept:
        kept_mask[index[a], index[b]] = True
    kept_mask = kept_mask[iu]
    positive = true_sym > 0
    return {
        "recall@0.1": float(kept_mask[true_sym >= 0.1].mean()),
        "recall@0.2": float(kept_mask[true_sym >= 0.2].mean()),
        "precision@0.1": float((true_sym[kept_mask] >= 0.1).mean()),
        "precision@0.05": float((true_sym[kept_mask] >= 0.05).mean()),
        "kept": len(kept) / len(true_sym),
        "spearman": float(spearmanr(est_sym[positive], true_sym[positive]).statistic),
    }


def _check_quality(features: Path, names: list[str], truth: np.ndarray, conf: dict) -> None:
    start = time.perf_counter()
    estimate = retrieval.estimate_overlap(features, names, conf)
    elapsed = time.perf_counter() - start
    assert estimate.dtype == np.float32 and estimate.shape == truth.shape
    assert estimate.min() >= 0 and estimate.max() <= 1
    np.testing.assert_array_equal(np.diag(estimate), 1)
    m = _evaluate(estimate, truth, names)
    print(" ".join(f"{k} {v:.3f}" for k, v in m.items()), f"estimate took {elapsed:.1f}s")
    # Measured on seeds 0/1/2 (20 views, 320x240, exhaustive): recall@0.1 1.00/0.96/0.97,
    # recall@0.2 1.00/0.97/0.99, precision@0.1 0.74/0.72/0.77, precision@0.05 0.84/0.88/0.92,
    # kept 0.96/0.72/0.77 of all pairs (72/54/61% have a true overlap >= 0.1), spearman
    # 0.94/0.81/0.89. Pairs of 0.1-0.2 true overlap are mostly views 60-130 degrees apart that
    # SIFT cannot verify: propagation along verified pairs reaches them.
    assert m["recall@0.1"] >= 0.95
    assert m["spearman"] >= 0.7
    # the pairs kept beyond those are mostly co-visible too (of all pairs, 75-81% are >= 0.05)
    assert m["precision@0.05"] >= 0.8
    assert m["recall@0.2"] >= 0.95


def test_overlap_matches_truth(occluded_scene):
    _check_quality(*occluded_scene, {})


def test_overlap_matches_truth_with_shortlist(occluded_scene, request):
    if request.node.callspec.id != "seed1":
        pytest.skip("one seed is enough for the shortlist path (the hardest seed)")
    features, names, truth = occluded_scene
    # recall@0.1 0.96 with top_k 10 (as exhaustive); 0.95 with top_k 8
    _check_quality(features, names, truth, {"exhaustive_below": 0, "top_k": 10})


def test_estimate_is_deterministic(occluded_scene, request):
    if request.node.callspec.id != "seed0":
        pytest.skip("once is enough")
    features, names, _ = occluded_scene
    names = names[:12]
    conf = {"exhaustive_below": 0, "top_k": 3, "seed": 3, "propagation_hops": 0}
    conf["kmeans_samples"] = 6000  # faster; the shortlist test runs the default
    a = retrieval.estimate_overlap(features, names, conf)
    np.testing.assert_array_equal(a, retrieval.estimate_overlap(features, names, conf))
    descs = retrieval.global_descriptors(features, names, conf)
    # without propagation, pairs that are not shortlisted are 0
    checked = set(retrieval.shortlist(descs, 3))
    assert len(checked) < 12 * 11 // 2
    for i, j in np.argwhere(a + a.T):
        assert i == j or (min(i, j), max(i, j)) in checked
    # neighbours in the camera sequence see most of each other: retrieval finds them
    assert sum((i, i + 1) in checked for i in range(11)) >= 9
    # propagation only adds: every checked value stays, some unchecked pairs become non-zero
    b = retrieval.estimate_overlap(features, names, {**conf, "propagation_hops": 16})
    assert (b >= a).all() and (b > a).sum() > 0


def test_check_pairs_batched_as_single(occluded_scene, request):
    if request.node.callspec.id != "seed0":
        pytest.skip("once is enough")
    features, names, truth = occluded_scene
    conf = retrieval._conf({"check_batch": 3})
    feats = [retrieval._check_features(features, n, 1024) for n in names[:6]]
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    batched = retrieval.check_pairs(feats, pairs, conf)
    for (i, j), (num, cov0, cov1, _) in zip(pairs, batched, strict=True):
        single = retrieval.check_pair(feats[i], feats[j], conf)
        # the same similarities up to the rounding of a larger product
        assert abs(num - single[0]) <= 2
        assert cov0 == pytest.approx(single[1], abs=0.05)
        assert cov1 == pytest.approx(single[2], abs=0.05)
        if i + 1 == j:  # 10 degrees apart, at least a third co-visible
            assert num >= 30 and min(cov0, cov1) > 0.3
            assert max(truth[i, j], truth[j, i]) > 0.3


def test_propagate_exact():
    # 0 <-> 1 <-> 2 <-> 3, a chain; values O[src, dst]
    src = np.array([0, 1, 1, 2, 2, 3])
    dst = np.array([1, 0, 2, 1, 3, 2])
    w = np.array([0.8, 0.6, 0.5, 0.5, 0.4, 0.9])
    out = retrieval.propagate(src, dst, w, 4, hops=1, floor=0.01)
    np.testing.assert_allclose(out[0, 2], 0.8 * 0.5, rtol=1e-6)
    np.testing.assert_allclose(out[2, 0], 0.5 * 0.6, rtol=1e-6)
    assert out[0, 3] == 0  # two hops away
    out = retrieval.propagate(src, dst, w, 4, hops=2, floor=0.01, gain=2.0)
    np.testing.assert_allclose(out[0, 2], 0.8 * min(1, 2 * 0.5), rtol=1e-6)
    np.testing.assert_allclose(out[0, 3], 0.8 * 1.0 * min(1, 2 * 0.4), rtol=1e-6)
    np.testing.assert_allclose(out[0, 1], 0.8)  # direct values stay when larger
    assert (np.diag(out) == 0).all()
    assert retrieval.propagate(src, dst, w, 4, hops=2, floor=0.3)[0, 3] == 0  # 0.8*.5*.4 < .3
    # the exponent flattens every step after the first
    out = retrieval.propagate(src, dst, w, 4, hops=2, floor=0.01, exponent=0.5)
    np.testing.assert_allclose(out[0, 3], 0.8 * 0.5**0.5 * 0.4**0.5, rtol=1e-6)
    np.testing.assert_allclose(out[3, 0], 0.9 * 0.5**0.5 * 0.6**0.5, rtol=1e-6)
    empty = np.zeros(0, np.int64)
    assert not retrieval.propagate(empty, empty, np.zeros(0), 3, hops=2, floor=0.01).any()


def _rot_y(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_relative_rotation_from_fundamental():
    rng = np.random.default_rng(0)
    size = np.array([320, 240])
    k = retrieval._guess_calibration(size)
    points = rng.uniform((-2, -1.5, 4), (2, 1.5, 7), (200, 3))
    rot, t = _rot_y(20), np.array([-1.0, 0.1, 0.2])  # camera 1 from camera 0

    def project(x: np.ndarray) -> np.ndarray:
        uv = x @ k.T
        return uv[:, :2] / uv[:, 2:]

    pts0, pts1 = project(points), project(points @ rot.T + t)
    fmat, _ = cv2.findFundamentalMat(pts0, pts1, cv2.FM_8POINT)
    est = retrieval.relative_rotation(fmat, pts0, pts1, (size, size))
    assert retrieval.turn_angle(est) == pytest.approx(20, abs=0.5)
    np.testing.assert_allclose(est, rot, atol=0.01)
    # a degenerate fundamental matrix gives the identity
    np.testing.assert_array_equal(
        retrieval.relative_rotation(np.zeros((3, 3)), pts0, pts1, (size, size)), np.eye(3)
    )


def test_propagate_drops_narrow_paths():
    # a chain 0-1-2-3 of views turning by 10 degrees each: 0-2 turns by 20, 0-3 by 30
    src = np.array([0, 1, 1, 2, 2, 3])
    dst = np.array([1, 0, 2, 1, 3, 2])
    w = np.full(6, 0.8)
    rot = np.stack([_rot_y(10 if a < b else -10) for a, b in zip(src, dst, strict=True)])
    out = retrieval.propagate(src, dst, w, 4, hops=4, floor=0.01, rotation=rot, min_angle=25)
    assert out[0, 2] == 0 and out[1, 3] == 0  # 20 degrees: would have been verified
    np.testing.assert_allclose(out[0, 3], 0.8**3, rtol=1e-6)
    np.testing.assert_allclose(out[3, 0], 0.8**3, rtol=1e-6)
    np.testing.assert_allclose(out[0, 1], 0.8)  # direct pairs stay whatever their angle
    # turning back and forth does not add up: 0 -> 1 -> 0' seen as 0 degrees
    rot_back = np.stack([_rot_y(10 if a % 2 == 0 else -10) for a in src])
    out = retrieval.propagate(src, dst, w, 4, hops=4, floor=0.01, rotation=rot_back, min_angle=5)
    assert out[0, 2] == 0 and out[0, 3] > 0  # 0-2: +10 then -10; 0-3: +10 -10 +10


def test_propagate_finds_the_best_path():
    # a weak direct pair 0-3 and a strong path 0-1-2-3, then 3-4: the strong path has more
    # pairs, so it is found in a later round and improves what the weak one gave 4
    edges = {(0, 1): 0.9, (1, 2): 0.9, (2, 3): 0.9, (0, 3): 0.1, (3, 4): 0.9}
    src = np.array([i for i, j in edges] + [j for i, j in edges])
    dst = np.array([j for i, j in edges] + [i for i, j in edges])
    w = np.array(list(edges.values()) * 2)
    out = retrieval.propagate(src, dst, w, 5, hops=1, floor=1e-3)
    np.testing.assert_allclose(out[0, 4], 0.1 * 0.9, rtol=1e-6)
    out = retrieval.propagate(src, dst, w, 5, hops=2, floor=1e-3)
    np.testing.assert_allclose(out[0, 3], 0.9**3, rtol=1e-6)
    np.testing.assert_allclose(out[0, 4], 0.1 * 0.9, rtol=1e-6)  # 0-1-2-3-4 has 4 pairs
    for hops in (3, 50):  # converged: more rounds change nothing
        out = retrieval.propagate(src, dst, w, 5, hops=hops, floor=1e-3)
        np.testing.assert_allclose(out[0, 4], 0.9**4, rtol=1e-6)
        np.testing.assert_allclose(out[4, 0], 0.9**4, rtol=1e-6)
        assert (np.diag(out) == 0).all()  # paths back to the start give nothing


def test_run_writes_and_skips(tmp_path):
    rng = np.random.default_rng(0)
    features = tmp_path / "features.h5"
    names = [f"img{i:02d}.png" for i in range(6)]
    base = rng.uniform(0, 1, (300, 128)).astype(np.float32)
    other = rng.permutation(base, axis=1)
    base_kpts = rng.uniform(0, 320, (300, 2)).astype(np.float32)
    with h5py.File(features, "w") as fd:
        for i, name in enumerate(names):
            # images 0-2 share one set of features (translated), 3-5 another; none across
            src = base if i < 3 else other
            write_features(
                fd,
                name,
                {
                    "keypoints": base_kpts + 3 * i,
                    "descriptors": src + rng.normal(scale=0.01, size=src.shape),
                    "scores": np.linspace(1, 0, 300),
                    "image_size": np.array([340, 340]),
                },
            )
    out = tmp_path / "overlap"
    paths = retrieval.run(features, out)
    assert set(paths) == {"overlap", "images", "pairs", "stamp"}
    assert paths["images"].read_text().splitlines() == names
    overlap = np.load(paths["overlap"])
    assert overlap.dtype == np.float32 and overlap.shape == (6, 6)
    expected = [
        (names[0], names[1]),
        (names[0], names[2]),
        (names[1], names[2]),
        (names[3], names[4]),
        (names[3], names[5]),
        (names[4], names[5]),
    ]
    assert read_pairs(paths["pairs"]) == retrieval.pairs_from_overlap(overlap, names) == expected
    assert not list(out.glob("*.tmp*"))

    def edit_pairs() -> None:
        paths["pairs"].write_text("edited\n")

    def redone() -> bool:
        retrieval.run(features, out)
        if paths["pairs"].read_text() == "edited\n":
            return False
        assert read_pairs(paths["pairs"]) == expected
        return True

    edit_pairs()  # a skipped run leaves the files alone, whatever their times
    assert not redone()
    retrieval.run(features, out, overwrite=True)
    assert read_pairs(paths["pairs"]) == expected

    edit_pairs()
    paths["images"].write_text("\n".join(names[:5]) + "\n")  # another image list: redo
    assert redone()

    edit_pairs()
    stat = features.stat()  # the features rewritten (here: only their time changed): redo
    os.utime(features, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))
    assert redone()
    edit_pairs()
    assert not redone()

    edit_pairs()  # another conf: redo, with its pairs
    retrieval.run(features, out, {"min_overlap": 1.01})
    assert read_pairs(paths["pairs"]) == []
    assert redone()

    edit_pairs()
    paths["stamp"].unlink()  # no stamp (an older run, or one cut short): redo
    assert redone()

    paths["overlap"].unlink()  # a missing file: redo
    retrieval.run(features, out)
    np.testing.assert_array_equal(np.load(paths["overlap"]), overlap)
    edit_pairs()
    assert not redone()
