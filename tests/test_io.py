import h5py
import numpy as np
import pytest

from groupmatch.io import (
    atomic_h5,
    list_feature_names,
    list_pairs_in_matches,
    names_to_pair,
    read_features,
    read_matches,
    read_pairs,
    write_features,
    write_matches,
    write_pairs,
)


def _features(n, d=8, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "keypoints": rng.uniform(0, 100, (n, 2)),
        "descriptors": rng.normal(size=(n, d)),
        "scores": rng.uniform(size=n),
        "image_size": (640, 480),
    }


def test_features_roundtrip_hloc_layout(tmp_path):
    path = tmp_path / "features.h5"
    with atomic_h5(path) as fd:
        write_features(fd, "a/b.jpg", _features(5))
        write_features(fd, "c.png", _features(0))
    assert list_feature_names(path) == ["a/b.jpg", "c.png"]
    with h5py.File(path, "r") as fd:  # hloc stores descriptors transposed, names as nested groups
        assert fd["a"]["b.jpg"]["descriptors"].shape == (8, 5)
        assert fd["a/b.jpg/keypoints"].dtype == np.float32
        assert list(fd["a/b.jpg/image_size"][()]) == [640, 480]
    feats = read_features(path, "a/b.jpg")
    np.testing.assert_allclose(feats["descriptors"], _features(5)["descriptors"], rtol=1e-6)
    assert read_features(path, "c.png")["keypoints"].shape == (0, 2)


def test_write_features_rejects_mismatched_descriptors(tmp_path):
    feats = _features(5)
    feats["descriptors"] = feats["descriptors"][:3]
    with (
        pytest.raises(ValueError, match="do not match 5 keypoints"),
        atomic_h5(tmp_path / "f.h5") as fd,
    ):
        write_features(fd, "x", feats)
    assert not (tmp_path / "f.h5").exists()
    assert not (tmp_path / "f.h5.tmp").exists()


def test_atomic_h5_keeps_old_file_when_writer_fails(tmp_path):
    path = tmp_path / "m.h5"
    with atomic_h5(path) as fd:
        write_matches(fd, "a", "b", np.array([1, -1]), np.array([0.5, 0]))
    with pytest.raises(RuntimeError), atomic_h5(path) as fd:
        write_matches(fd, "a", "c", np.array([0]), np.array([1.0]))
        raise RuntimeError("killed")
    assert list_pairs_in_matches(path) == {"a/b"}


def test_matches_either_order_and_names_with_slashes(tmp_path):
    path = tmp_path / "m.h5"
    assert names_to_pair("d/x.jpg", "y.jpg") == "d-x.jpg/y.jpg"
    with atomic_h5(path) as fd:
        write_matches(fd, "d/x.jpg", "y.jpg", np.array([2, -1, 0]), np.array([0.9, 0.0, 0.4]))
    idx, scores = read_matches(path, "d/x.jpg", "y.jpg")
    np.testing.assert_array_equal(idx, [[0, 2], [2, 0]])
    np.testing.assert_allclose(scores, [0.9, 0.4])
    idx_rev, _ = read_matches(path, "y.jpg", "d/x.jpg")
    np.testing.assert_array_equal(idx_rev, [[2, 0], [0, 2]])
    with pytest.raises(KeyError, match="not in"):
        read_matches(path, "y.jpg", "z.jpg")


def test_pairs_file_roundtrip_and_errors(tmp_path):
    path = tmp_path / "pairs.txt"
    write_pairs(path, [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg")])
    assert path.read_text() == "a.jpg b.jpg\na.jpg c.jpg\n"
    assert read_pairs(path) == [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg")]
    path.write_text("a.jpg b.jpg c.jpg\n")
    with pytest.raises(ValueError, match="expected 'name0 name1'"):
        read_pairs(path)
