import numpy as np
import torch

from groupmatch.matching import NearestNeighborMatcher, mutual_nn, pad_stack


def _unit(x):
    x = torch.as_tensor(x, dtype=torch.float32)
    return x / x.norm(dim=-1, keepdim=True)


def test_mutual_nn_hand_made():
    d0 = _unit([[1, 0, 0], [0, 1, 0], [0.9, 0.1, 0]])
    d1 = _unit([[0, 1, 0.1], [1, 0.05, 0], [0, 0, 1]])
    m0, s0 = mutual_nn(d0[None], d1[None])
    # 0 <-> 1 mutual; 1 <-> 0 mutual; 2's nearest is 1 but 1 prefers 0
    assert m0[0].tolist() == [1, 0, -1]
    assert s0[0, 2] == 0 and s0[0, 0] > 0.99


def test_ratio_test_rejects_ambiguous():
    d0 = _unit([[1, 0, 0]])
    d1 = _unit([[1, 0.30, 0], [1, -0.32, 0], [0, 0, 1]])
    assert mutual_nn(d0[None], d1[None])[0][0].tolist() == [0]
    assert mutual_nn(d0[None], d1[None], ratio_test=0.8)[0][0].tolist() == [-1]


def test_padding_does_not_change_results():
    rng = np.random.default_rng(0)
    descs = [rng.normal(size=(n, 16)) for n in (30, 12, 0, 25)]
    descs = [d / np.linalg.norm(d, axis=1, keepdims=True) if len(d) else d for d in descs]
    feats = [
        {"descriptors": d.astype(np.float32), "keypoints": np.zeros((len(d), 2))} for d in descs
    ]
    matcher = NearestNeighborMatcher()
    batch = [(feats[0], feats[1]), (feats[3], feats[0]), (feats[2], feats[1]), (feats[1], feats[2])]
    together = matcher(batch)
    for pair, (m0, s0) in zip(batch, together, strict=True):
        alone_m0, alone_s0 = matcher([pair])[0]
        np.testing.assert_array_equal(m0, alone_m0)
        np.testing.assert_allclose(s0, alone_s0, atol=1e-6)
        assert len(m0) == len(pair[0]["keypoints"])
    assert (together[3][0] == -1).all()


def test_pad_stack_mask():
    out, mask = pad_stack([np.ones((2, 3)), np.ones((0, 3))], 3)
    assert out.shape == (2, 2, 3)
    assert mask.tolist() == [[True, True], [False, False]]
