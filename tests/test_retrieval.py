"""The overlap stage: retrieval shortlist, geometric check and co-visibility estimate."""

from __future__ import annotations

import os
import time
from pathlib import Path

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

SYNTH_IMAGES = 24
SYNTH_SIZE = (320, 240)
FEATURES_CONF = {"type": "sift", "max_keypoints": 1024, "resize_max": 1024}


@pytest.fixture(scope="module", params=[0, 1, 2], ids=lambda s: f"seed{s}")
def occluded_scene(request, tmp_path_factory) -> tuple[Path, list[str], np.ndarray]:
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
    """Recall of the kept pairs among pairs with max(O[i, j], O[j, i]) >= 0.1 / 0.2, precision
    (share of kept pairs with that >= 0.1) and Spearman rho over pairs with a true overlap."""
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
        "precision": float((true_sym[kept_mask] >= 0.1).mean()),
        "spearman": float(spearmanr(est_sym[positive], true_sym[positive]).statistic),
        "kept": len(kept),
        "all": len(true_sym),
    }


def _check_quality(features: Path, names: list[str], truth: np.ndarray, conf: dict) -> None:
    start = time.perf_counter()
    estimate = retrieval.estimate_overlap(features, names, conf)
    elapsed = time.perf_counter() - start
    assert estimate.dtype == np.float32 and estimate.shape == truth.shape
    assert estimate.min() >= 0 and estimate.max() <= 1
    np.testing.assert_array_equal(np.diag(estimate), 1)
    m = _evaluate(estimate, truth, names)
    print(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    print(f"estimate took {elapsed:.1f}s")
    # Measured on seeds 0/1/2 (24 views, 320x240, exhaustive): recall@0.1 0.99/0.85/0.96,
    # recall@0.2 1/1/1, precision 0.81/0.88/0.79, spearman 0.94/0.86/0.88. Pairs of 0.1-0.2 true
    # overlap are mostly views 60-130 degrees apart that SIFT cannot verify; only propagation
    # along verified pairs reaches some of them.
    assert m["recall@0.2"] >= 0.9
    assert m["recall@0.1"] >= 0.75
    assert m["precision"] >= 0.75
    assert m["spearman"] >= 0.7
    assert m["kept"] < 0.75 * m["all"]


def test_overlap_matches_truth(occluded_scene):
    _check_quality(*occluded_scene, {})


def test_overlap_matches_truth_with_shortlist(occluded_scene, request):
    if request.node.callspec.id != "seed1":
        pytest.skip("one seed is enough for the shortlist path (the slowest test)")
    features, names, truth = occluded_scene
    _check_quality(features, names, truth, {"exhaustive_below": 0, "top_k": 8})


def test_estimate_is_deterministic(occluded_scene, request):
    if request.node.callspec.id != "seed0":
        pytest.skip("once is enough")
    features, names, _ = occluded_scene
    names = names[:12]
    conf = {"exhaustive_below": 0, "top_k": 3, "seed": 3, "propagation_hops": 0}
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
    assert set(paths) == {"overlap", "images", "pairs"}
    assert paths["images"].read_text().splitlines() == names
    overlap = np.load(paths["overlap"])
    assert overlap.dtype == np.float32 and overlap.shape == (6, 6)
    assert read_pairs(paths["pairs"]) == retrieval.pairs_from_overlap(overlap, names)
    assert read_pairs(paths["pairs"]) == [
        (names[0], names[1]),
        (names[0], names[2]),
        (names[1], names[2]),
        (names[3], names[4]),
        (names[3], names[5]),
        (names[4], names[5]),
    ]
    assert not list(out.glob("*.tmp*"))

    stamp = {k: p.stat().st_mtime_ns for k, p in paths.items()}
    paths["pairs"].write_text("edited\n")  # a skipped run leaves the files alone
    os.utime(paths["pairs"], ns=(stamp["pairs"], stamp["pairs"]))
    retrieval.run(features, out)
    assert paths["pairs"].read_text() == "edited\n"

    retrieval.run(features, out, overwrite=True)
    assert read_pairs(paths["pairs"]) == retrieval.pairs_from_overlap(overlap, names)

    paths["pairs"].write_text("edited\n")
    paths["images"].write_text("\n".join(names[:5]) + "\n")  # another image list: redo
    retrieval.run(features, out)
    assert read_pairs(paths["pairs"]) == retrieval.pairs_from_overlap(overlap, names)

    paths["pairs"].write_text("edited\n")
    old = stamp["overlap"] - 10**9
    os.utime(paths["pairs"], ns=(old, old))  # older than the features: redo
    retrieval.run(features, out)
    assert read_pairs(paths["pairs"]) == retrieval.pairs_from_overlap(overlap, names)

    paths["overlap"].unlink()  # a missing file: redo
    retrieval.run(features, out)
    np.testing.assert_array_equal(np.load(paths["overlap"]), overlap)
