"""The overlap stage: retrieval shortlist, geometric check and co-visibility estimate."""

from __future__ import annotations

import json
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


def test_frame_order_compares_numbers_as_numbers():
    names = ["f10.png", "f9.png", "f100.png", "a.png", "f2.png"]
    assert [names[k] for k in retrieval.frame_order(names)] == [
        "a.png", "f2.png", "f9.png", "f10.png", "f100.png",
    ]  # fmt: skip


def test_sequential_pairs_window_and_loop_closures():
    assert retrieval.sequential_pairs(4, 1) == [(0, 1), (1, 2), (2, 3)]
    assert retrieval.sequential_pairs(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert retrieval.sequential_pairs(3, 5) == [(0, 1), (0, 2), (1, 2)]
    # a path that comes back: frame 7 looks like frame 0, frame 6 like frame 1
    descs = _unit2d([0, 40, 80, 120, 160, 200, 41, 1])
    loops = retrieval.sequential_pairs(8, 2, descs, num_loop=1)
    window = retrieval.sequential_pairs(8, 2)
    # each frame with its nearest beyond 2 frames: 0-7 and 1-6 close the loop; 2 and 3 find 6,
    # 4 finds 1, 5 finds 2 (their nearer neighbours are inside the window)
    assert sorted(set(loops) - set(window)) == [(0, 7), (1, 4), (1, 6), (2, 5), (2, 6), (3, 6)]
    assert retrieval.sequential_pairs(8, 2, descs, num_loop=0) == window
    with pytest.raises(ValueError, match="at least 1 frame"):
        retrieval.sequential_pairs(8, 0)


def test_expansion_pairs_take_each_images_strongest_weak_links():
    O = np.array(
        [
            [1.0, 0.5, 0.05, 0.02, 0.0],
            [0.5, 1.0, 0.08, 0.0, 0.03],
            [0.05, 0.08, 1.0, 0.3, 0.0],
            [0.02, 0.0, 0.3, 1.0, 0.0],
            [0.0, 0.03, 0.0, 0.0, 1.0],
        ]
    )
    candidates = [(0, 1), (2, 3)]
    # shared tracks under 0.1, not candidates: 0-2, 0-3, 1-2, 1-4
    assert retrieval.expansion_pairs(O, candidates, 0.1, 9) == [(0, 2), (0, 3), (1, 2), (1, 4)]
    # one a image: 0 -> 2, 1 -> 2, 2 -> 1, 3 -> 0, 4 -> 1
    assert retrieval.expansion_pairs(O, candidates, 0.1, 1) == [(0, 2), (0, 3), (1, 2), (1, 4)]
    assert retrieval.expansion_pairs(O, [(0, 2), (1, 2)], 0.1, 1) == [(0, 3), (1, 4)]
    assert retrieval.expansion_pairs(O, candidates, 0.04, 9) == [(0, 3), (1, 4)]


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


def test_mutual_nn():
    d0 = _unit2d([0, 90, 180, 45])
    d1 = _unit2d([2, 92, 44])  # 0->0, 1->1, 3->2 mutual; 180 is nearest to 92 but not mutual
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, d1), [[0, 0], [1, 1], [3, 2]])
    assert len(retrieval.mutual_nn(d0, d1, ratio=0.1)) == 3  # all are 10x closer than 2nd best
    # 22.5 is as near to 0 as to 45: mutual with 0, but ambiguous; 200 -> 180 is clear
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, _unit2d([22.5, 200])), [[0, 0], [2, 1]])
    np.testing.assert_array_equal(retrieval.mutual_nn(d0, _unit2d([22.5, 200]), 0.9), [[2, 1]])


def test_pairs_to_match_keeps_every_candidate():
    names = ["a", "b", "c", "d"]
    overlap = np.eye(4, dtype=np.float32)
    overlap[0, 3] = overlap[3, 0] = 0.2  # shares tracks through a third view: matched too
    overlap[1, 2] = overlap[2, 1] = 0.05  # below min_overlap, but a candidate: matched
    candidates = [(2, 1), (0, 1), (1, 2)]  # either order, repeated: once each, in row order
    assert retrieval.pairs_to_match(overlap, names, candidates, 0.1) == [
        ("a", "b"),
        ("a", "d"),
        ("b", "c"),
    ]
    assert retrieval.pairs_to_match(overlap, names, [], 0.3) == []


def test_unknown_option():
    with pytest.raises(ValueError, match="unknown retrieval options: \\['topk'\\]"):
        retrieval.estimate_overlap(Path("x.h5"), [], {"topk": 3})


# --- on synthetic scenes with ground-truth co-visibility --------------------------------------

SYNTH_IMAGES = 20  # 24 views take 1.3x as long; the numbers for 24 are in the report
SYNTH_SIZE = (320, 240)
FEATURES_CONF = {"type": "disk", "max_keypoints": 1024, "resize_max": 1024}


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
    truth = np.load(root / "gt" / "covisibility.npy")
    assert truth.shape == (len(names), len(names)) == (SYNTH_IMAGES, SYNTH_IMAGES)
    return features, names, truth


def _evaluate(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Against the true D2-Net overlap, over all pairs: Spearman, mean absolute error, and the
    recall of the pairs with a true overlap >= 0.1 among those the estimate puts >= 0.1."""
    iu = np.triu_indices(len(truth), 1)
    est, ref = estimate[iu], truth[iu]
    return {
        "spearman": float(spearmanr(est, ref).statistic),
        "mae": float(np.abs(est - ref).mean()),
        "recall@0.1": float((est[ref >= 0.1] >= 0.1).mean()),
    }


def _check_quality(features: Path, names: list[str], truth: np.ndarray, conf: dict) -> dict:
    start = time.perf_counter()
    estimate = retrieval.estimate_overlap(features, names, conf)
    elapsed = time.perf_counter() - start
    assert estimate.dtype == np.float32 and estimate.shape == truth.shape
    assert estimate.min() >= 0 and estimate.max() <= 1
    np.testing.assert_array_equal(estimate, estimate.T)
    np.testing.assert_array_equal(np.diag(estimate), 1)
    m = _evaluate(estimate, truth)
    print(" ".join(f"{k} {v:.3f}" for k, v in m.items()), f"estimate took {elapsed:.1f}s")
    return m


def test_overlap_matches_truth(occluded_scene):
    m = _check_quality(*occluded_scene, {})
    # Measured on seeds 0/1/2 (20 views 10 degrees apart, 320x240, DISK 1024, all pairs):
    # spearman 0.96/0.83/0.81, mae 0.104/0.078/0.079, recall@0.1 0.61/0.57/0.55. The estimate
    # is low on wide pairs, whose features do not match (the truth counts every surface sample
    # both views see): a third to two fifths of the pairs with a true overlap of 0.1 or more
    # get less. Pair selection does not depend on it (every candidate pair is matched).
    assert m["spearman"] >= 0.75
    assert m["mae"] <= 0.12
    assert m["recall@0.1"] >= 0.5


def test_overlap_matches_truth_with_shortlist(occluded_scene, request):
    if request.node.callspec.id != "seed1":
        pytest.skip("one seed is enough for the shortlist path")
    features, names, truth = occluded_scene
    # the shortlist checks fewer pairs; tracks through third views fill the others
    m = _check_quality(features, names, truth, {"exhaustive_below": 0, "top_k": 6})
    # measured: spearman 0.81, mae 0.079 (all pairs checked: 0.83, 0.078)
    assert m["spearman"] >= 0.75
    assert m["mae"] <= 0.1


def test_estimate_is_deterministic(occluded_scene, request):
    if request.node.callspec.id != "seed0":
        pytest.skip("once is enough")
    features, names, _ = occluded_scene
    names = names[:12]
    conf = {"exhaustive_below": 0, "top_k": 3, "seed": 3, "third_views": False}
    conf["kmeans_samples"] = 6000  # faster; the shortlist test runs the default
    a, added = retrieval.overlap_and_pairs(features, names, conf)
    np.testing.assert_array_equal(a, retrieval.estimate_overlap(features, names, conf))
    shortlisted = set(retrieval.candidate_pairs(features, names, conf))
    assert len(shortlisted) < 12 * 11 // 2
    # the expansion checked pairs sharing tracks beyond the shortlist; some passed
    assert added and not set(added) & shortlisted
    checked = shortlisted | set(added)
    # without third views, pairs that were not checked are 0
    for i, j in np.argwhere(a > 0):
        assert i == j or (min(i, j), max(i, j)) in checked
    # neighbours in the camera sequence see most of each other: retrieval finds them
    assert sum((i, i + 1) in checked for i in range(11)) >= 9
    # tracks through third views: the checked pairs keep a value, unchecked pairs gain one
    b = retrieval.estimate_overlap(features, names, {**conf, "third_views": True})
    assert ((a > 0) <= (b > 0)).all() and ((b > 0) & (a == 0)).sum() > 0


def test_check_pairs_batched_as_single(occluded_scene, request):
    if request.node.callspec.id != "seed0":
        pytest.skip("once is enough")
    features, names, truth = occluded_scene
    conf = retrieval._conf({"check_batch": 3})
    feats = [retrieval._check_features(features, n, 1024) for n in names[:6]]
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6)]
    batched = retrieval.check_pairs(feats, pairs, conf)
    for (i, j), inliers in zip(pairs, batched, strict=True):
        single = retrieval.check_pair(feats[i], feats[j], conf)
        # the same similarities up to the rounding of a larger product
        assert abs(len(inliers) - len(single)) <= 2
        common = {tuple(m) for m in inliers} & {tuple(m) for m in single}
        assert len(common) >= min(len(inliers), len(single)) - 2
        if i + 1 == j:  # 10 degrees apart, at least a third co-visible
            assert len(inliers) >= 30
            assert truth[i, j] > 0.3


def test_check_tracks_join_pairs_through_third_views():
    # three images see the same 40 points: 0-1 and 1-2 verify, 0-2 is not checked
    rng = np.random.default_rng(4)
    desc = retrieval._normalize(rng.normal(size=(40, 16)).astype(np.float32))
    pts, parallax = rng.uniform(0, 300, (40, 2)), rng.uniform(0.5, 1.5, (40, 1))
    feats = []
    for shift in (0.0, 10.0, 20.0):  # a sideways move: parallax along one direction
        feats.append(
            {
                "keypoints": (pts + parallax * [shift, 0.3 * shift]).astype(np.float32),
                "descriptors": desc,
                "image_size": np.array([320, 320]),
            }
        )
    feats[1]["keypoints"][:10] += [-12.0, 40.0]  # 10 of image 1 leave their epipolar lines
    conf = retrieval._conf({"min_inliers": 10})
    track_ids, verified = retrieval.check_tracks(feats, [(0, 1), (1, 2)], conf)
    assert verified == [(0, 1), (1, 2)]
    assert all((t[10:] >= 0).all() for t in track_ids)
    np.testing.assert_array_equal(track_ids[0][10:], track_ids[2][10:])  # through image 1
    assert (track_ids[1][:10] == -1).all()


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
    # six images: every pair is matched, whatever the check says
    expected = retrieval.exhaustive_pairs(names)
    assert read_pairs(paths["pairs"]) == expected
    # the two sets of three share every track among themselves and nothing across
    np.testing.assert_array_equal(overlap > 0.9, np.kron(np.eye(2), np.ones((3, 3))) > 0)
    assert retrieval.pairs_from_overlap(overlap, names) == [
        (names[a], names[b]) for a, b in [(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5)]
    ]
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
    stat = features.stat()  # the features file touched, its content the same: kept
    os.utime(features, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1))
    assert not redone()
    assert json.loads(paths["stamp"].read_text())["features"]["mtime_ns"] == stat.st_mtime_ns + 1
    with h5py.File(features, "a") as fd:  # a photo's record restamped (attributes only): kept
        fd[names[0]].attrs["source_mtime_ns"] = 7
    assert not redone()
    with h5py.File(features, "a") as fd:  # one keypoint moved: redo
        fd[names[2]]["keypoints"][0, 0] += 0.5
    assert redone()
    edit_pairs()
    assert not redone()

    edit_pairs()  # another conf: redo, with its pairs (the shortlist, and the pairs sharing tracks)
    retrieval.run(features, out, {"exhaustive_below": 0, "top_k": 1, "min_overlap": 1.01})
    assert 3 <= len(read_pairs(paths["pairs"])) < len(expected)
    assert redone()

    edit_pairs()
    paths["stamp"].unlink()  # no stamp (an older run, or one cut short): redo
    assert redone()

    paths["overlap"].unlink()  # a missing file: redo
    retrieval.run(features, out)
    np.testing.assert_array_equal(np.load(paths["overlap"]), overlap)
    edit_pairs()
    assert not redone()


def test_run_with_a_given_overlap(tmp_path):
    rng = np.random.default_rng(0)
    features = tmp_path / "features.h5"
    names = [f"img{i}.png" for i in range(4)]
    with h5py.File(features, "w") as fd:
        for name in names:
            write_features(
                fd,
                name,
                {
                    "keypoints": rng.uniform(0, 320, (50, 2)).astype(np.float32),
                    "descriptors": rng.normal(size=(50, 16)).astype(np.float32),
                    "scores": np.linspace(1, 0, 50),
                    "image_size": np.array([320, 320]),
                },
            )
    # the user's rows in another order: img3, img2, img1, img0
    mine = np.array(
        [[1, 0.5, 0, 0.2], [0.5, 1, 0.05, 0], [0, 0.05, 1, 0], [0.2, 0, 0, 1]], np.float32
    )
    np.save(tmp_path / "mine.npy", mine)
    (tmp_path / "names.txt").write_text("\n".join(reversed(names)) + "\n")
    out = tmp_path / "out"

    def run(conf=None):
        mine, names_file = tmp_path / "mine.npy", tmp_path / "names.txt"
        return retrieval.run(features, out, conf, overlap_path=mine, names_path=names_file)

    paths = run()
    np.testing.assert_array_equal(np.load(paths["overlap"]), mine[::-1, ::-1])
    assert read_pairs(paths["pairs"]) == retrieval.exhaustive_pairs(names)  # 4 images: all
    # above exhaustive_below, the pairs are the user's co-visible ones
    paths = run({"exhaustive_below": 2})
    assert read_pairs(paths["pairs"]) == [("img0.png", "img3.png"), ("img2.png", "img3.png")]
    # another file: redone
    np.save(tmp_path / "mine.npy", np.eye(4))
    paths = run({"exhaustive_below": 2})
    assert read_pairs(paths["pairs"]) == []
