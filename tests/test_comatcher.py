"""CoMatcher: equivalence with LightGlue when untrained, the multi-view blocks, shapes, weights."""

from __future__ import annotations

import copy
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from groupmatch.connecting import connect_group
from groupmatch.errors import GroupmatchError
from groupmatch.matching import LightGlueMatcher
from groupmatch.models.comatcher import (
    CoMatcher,
    SourceCrossBlock,
    TargetCrossBlock,
    _Kept,
    _mates_in_play,
    confident_mates,
    correlate,
    correlation_weights,
    group_inputs,
    match_group,
    match_group_matches0,
    mates_tensor,
    nearest_points,
    theta_schedule,
)
from groupmatch.models.lightglue import LightGlue, apply_rotary, pad_features

SCENE = Path(__file__).parents[1].parent / "shared" / "datasets" / "fountain-P11"
NO_ADAPT = {"depth_confidence": -1, "width_confidence": -1}
FULL = {"depth_confidence": -1, "width_confidence": -1}  # CoMatcher without adaptivity
OUT_KEYS = ("matches0", "matches1", "matching_scores0", "matching_scores1", "log_assignment")


pytestmark = pytest.mark.usefixtures("one_thread")


def subset(f: dict, n: int) -> dict:
    return {**f, "keypoints": f["keypoints"][:n], "descriptors": f["descriptors"][:n]}


@pytest.fixture(scope="module")
def group():
    """DISK features (256 points) of fountain-P11 images 0-4 at 512 px: sources 0-3 (cut to
    different sizes), target 4, and the sources' intra-group tracks from LightGlue."""
    if not SCENE.is_dir():
        pytest.skip("shared datasets are missing")
    from groupmatch.features.disk import DISK

    extractor = DISK({"max_keypoints": 256}, device="cpu")
    feats = []
    for k in range(5):
        image = cv2.cvtColor(cv2.imread(str(SCENE / "images" / f"{k:04d}.jpg")), cv2.COLOR_BGR2RGB)
        h, w = image.shape[:2]
        s = 512 / max(h, w)
        small = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        f = extractor(small)
        f["image_size"] = np.array([small.shape[1], small.shape[0]], np.int64)
        feats.append(f)
    sources = [feats[0], subset(feats[1], 200), feats[2], subset(feats[3], 230)]
    lightglue = LightGlue(NO_ADAPT).eval()
    track_ids, _ = connect_group(sources, LightGlueMatcher({"batch_size": 8}, device="cpu"))
    return {"sources": sources, "target": feats[4], "tracks": track_ids, "lightglue": lightglue}


def lightglue_pair(model: LightGlue, f0: dict, f1: dict, dtype: torch.dtype) -> dict:
    data = {}
    for i, f in enumerate((f0, f1)):
        data.update({f"{k}{i}": v.to(dtype) for k, v in pad_features([f]).items() if k != "mask"})
    if dtype != torch.float32:
        model = copy.deepcopy(model).to(dtype)
    with torch.inference_mode():
        return model(data)


def run(model: CoMatcher, data: dict, dtype: torch.dtype = torch.float32) -> dict:
    data = {k: v.to(dtype) if v.is_floating_point() else v for k, v in data.items()}
    with torch.inference_mode():
        return model.to(dtype)(data)


def set_gates(model: CoMatcher, value: float) -> None:
    with torch.no_grad():
        for block in (*model.source_cross, *model.target_cross):
            block.gate.fill_(value)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize(
    "conf",
    [
        {"correlation": False, "multiview": False, **FULL},
        {"correlation": False, "skip_zero_gates": False, **FULL},  # gates run
    ],
    ids=["trunk", "zero-gates"],
)
def test_zero_gates_without_correlation_equal_parallel_lightglue(group, conf, dtype):
    model = CoMatcher(conf).eval()
    pred = run(model, group_inputs(group["target"], group["sources"], group["tracks"]), dtype)
    tol = 1e-9 if dtype == torch.float64 else 1e-4  # log values reach -50: relative too
    for k, f in enumerate(group["sources"]):
        ref = lightglue_pair(group["lightglue"], f, group["target"], dtype)
        n = len(f["keypoints"])
        assert (ref["matches0"] > -1).sum() > 40
        assert torch.equal(pred["matches0"][k, :n], ref["matches0"][0])
        assert torch.equal(pred["matches1"][k], ref["matches1"][0])
        assert (pred["matches0"][k, n:] == -1).all()
        for key in ("matching_scores0", "matching_scores1"):
            got = pred[key][k, :n] if key.endswith("0") else pred[key][k]
            torch.testing.assert_close(got, ref[key][0], atol=tol, rtol=0)
        log = pred["log_assignment"][k]
        expected = ref["log_assignment"][0]
        torch.testing.assert_close(log[:n, :-1], expected[:n, :-1], atol=tol, rtol=tol)
        torch.testing.assert_close(log[:n, -1], expected[:n, -1], atol=tol, rtol=tol)
        torch.testing.assert_close(log[-1], expected[-1], atol=tol, rtol=tol)
        assert torch.isinf(log[n:-1, :-1]).all()


def test_the_group_shares_the_target_self_attention_of_layer_0(group):
    """The target copies are one tensor until the first cross-attention: layer 0's self-attention
    sees the target once per group, later layers once per pair (outputs: the test above)."""
    model = CoMatcher(FULL).eval()
    t = len(group["target"]["keypoints"])
    sources = [
        subset(f, min(len(f["keypoints"]), t - 1 - k)) for k, f in enumerate(group["sources"])
    ]
    tracks = [ids[: len(f["keypoints"])] for ids, f in zip(group["tracks"], sources, strict=True)]
    calls: dict[int, int] = {}
    hooks = [
        layer.self_attn.register_forward_pre_hook(
            lambda _m, args, i=i: calls.__setitem__(i, calls.get(i, 0) + (args[0].shape[1] == t))
        )
        for i, layer in enumerate(model.lightglue.transformers[:2])
    ]
    try:
        run(model, group_inputs(group["target"], sources, tracks))
    finally:
        for h in hooks:
            h.remove()
    assert calls == {0: 1, 1: len(sources)}  # the sources have fewer points than the target


def test_one_source_is_lightglue(group):
    # Correlation and multiview on: nothing to share with one source.
    model = CoMatcher(FULL).eval()
    source, target = group["sources"][1], group["target"]
    got = match_group(model, target, [source], [np.full(len(source["keypoints"]), -1)])
    ref = lightglue_pair(group["lightglue"], source, target, torch.float32)
    m0 = ref["matches0"][0].numpy()
    np.testing.assert_array_equal(got[0][0], np.stack([np.flatnonzero(m0 > -1), m0[m0 > -1]], 1))
    np.testing.assert_allclose(got[0][1], ref["matching_scores0"][0].numpy()[m0 > -1], atol=1e-5)


WIDTH = pytest.mark.parametrize("width", [0.99, -1], ids=["pruning", "no-pruning"])


@WIDTH
def test_adaptive_depth_one_source_equals_adaptive_lightglue(group, width):
    """M = 1: CoMatcher's early stop and point pruning are LightGlue's."""
    model = CoMatcher(width_confidence=width).eval()
    lightglue = LightGlue(width_confidence=width).eval()
    target = group["target"]
    stops = []
    for k, source in enumerate(group["sources"]):
        data = group_inputs(target, [source], [group["tracks"][k]])
        pred = run(model, data)
        ref = lightglue_pair(lightglue, source, target, torch.float32)
        assert pred["stop"] == ref["stop"]
        assert pred["confidences"].shape == (min(ref["stop"], 8), 1, len(source["keypoints"]))
        assert torch.equal(pred["matches0"][0], ref["matches0"][0])
        assert torch.equal(pred["matches1"][0], ref["matches1"][0])
        torch.testing.assert_close(
            pred["matching_scores0"][0], ref["matching_scores0"][0], atol=1e-5, rtol=0
        )
        stops.append(ref["stop"])
    assert min(stops) < 9  # the pairs really stop early


@WIDTH
def test_adaptive_depth_stops_each_pair_at_its_lightglue_depth(group, width):
    """M = 4, zero gates, no correlation: every pair stops where single-pair adaptive LightGlue
    stops and has its matches (with its point pruning, or without), although pairs that stopped
    stay in the pass as context and the pairs prune different points."""
    sources, target = group["sources"], group["target"]
    lightglue = LightGlue(width_confidence=width).eval()
    singles = [lightglue_pair(lightglue, f, target, torch.float32) for f in sources]
    model = CoMatcher(correlation=False, width_confidence=width).eval()
    pred = run(model, group_inputs(target, sources, group["tracks"]))
    if width > 0:  # pruned as LightGlue prunes: a point survives each step it survived there
        for k, f in enumerate(sources):
            n = len(f["keypoints"])
            steps = singles[k]["stop"]  # 1 + the pruning steps, one after each layer but the last
            kept_lg = singles[k]["prune0"][0] == steps
            assert torch.equal(pred["kept_s"][k, :n], kept_lg)
            assert not pred["kept_s"][k, n:].any()
            kept_t = singles[k]["prune1"][0] == steps
            assert torch.equal(pred["kept_t"][k], kept_t)
        assert not pred["kept_s"][:, :200].all()  # something was pruned
    own = [r["stop"] for r in singles]
    assert pred["stops"].tolist() == own and pred["stop"] == max(own)
    assert len(set(own)) > 1 and max(own) < 9  # pairs stop at different layers
    for k, f in enumerate(sources):
        n = len(f["keypoints"])
        assert torch.equal(pred["matches0"][k, :n], singles[k]["matches0"][0])
        assert torch.equal(pred["matches1"][k], singles[k]["matches1"][0])
        # float32: masked padding and LightGlue's exact subsets round differently
        torch.testing.assert_close(
            pred["matching_scores0"][k, :n], singles[k]["matching_scores0"][0], atol=1e-4, rtol=0
        )
        # Confidences exist up to the pair's own stop, NaN after it.
        conf = pred["confidences"][:, k, :n]
        assert conf.shape[0] == min(max(own), 8)
        assert not conf[: own[k]].isnan().any() and conf[own[k] :].isnan().all()


def test_adaptive_depth_with_stopped_pairs_as_context(group):
    """Gated and correlated: pairs stop at different layers, and those that stop first have the
    results of a full-depth pass cut at that layer (the model is the same up to there)."""
    sources, target = group["sources"], group["target"]
    model = CoMatcher(theta=(0.95, 0.99), width_confidence=-1).eval()
    set_gates(model, 0.1)
    data = group_inputs(target, sources, group["tracks"])
    pred = run(model, data)
    stops = pred["stops"]
    assert stops.min() < stops.max() <= 9 and pred["stop"] == int(stops.max())
    # Run everything to the first pair's stopping layer: the pairs stopping there agree.
    first = int(stops.min())
    capped = CoMatcher(theta=(0.95, 0.99), depth_confidence=-1, width_confidence=-1).eval()
    capped.load_state_dict(model.state_dict())
    capped.lightglue.conf["n_layers"] = first
    ref = run(capped, data)
    for k in torch.nonzero(stops == first).squeeze(1).tolist():
        assert torch.equal(pred["matches0"][k], ref["matches0"][k])


def test_adaptive_depth_only_in_inference(group):
    """Training (grad enabled) and depth_confidence -1 run all layers; inference stops early."""
    sources, target = group["sources"][:2], group["target"]
    data = group_inputs(target, sources, group["tracks"][:2])
    model = CoMatcher()
    assert run(model.eval(), data)["stop"] < 9
    model.train()
    pred = model(data)  # gradients enabled, as in training
    assert pred["stop"] == 9 and pred["confidences"].shape == (8, 2, 256)
    assert pred["log_assignment"].requires_grad
    with torch.no_grad():
        assert model.eval()(data)["stop"] < 9
        assert model.train()(data)["stop"] == 9
    assert run(CoMatcher(depth_confidence=-1).eval(), data)["stop"] == 9


def test_confident_mates_and_rows_without_mates():
    conf = torch.tensor([[0.2, 0.9], [0.5, 0.1], [0.9, 0.3]])
    mates = torch.full((3, 3, 2), -1)
    mates[0, 1, 0], mates[0, 2, 0] = 1, 0  # point 0 of source 0: mates 0.1 and 0.9
    mates[1, 0, 1], mates[2, 0, 0] = 0, 0  # mates 0.2 (> 0.1) and 0.2 (< 0.9)
    kept = confident_mates(conf, mates)
    assert kept[0, 1, 0] == -1 and kept[0, 2, 0] == 0
    assert kept[1, 0, 1] == 0 and kept[2, 0, 0] == -1
    assert (kept[mates < 0] == -1).all()
    # An affected row whose mates were all dropped keeps its own distribution.
    rows, sources, weights = correlation_weights(conf, kept, torch.tensor([[True, False]] * 3))
    assert rows.tolist() == [0, 2, 4]
    torch.testing.assert_close(weights[2], torch.tensor([1.0, 0, 0, 0]))
    torch.testing.assert_close(weights[0], torch.tensor([0.2, 0, 0, 0.8]))
    assert sources[0, 3] == 2 * 2 + 0


def test_mates_tensor_from_tracks():
    tracks = [np.array([0, -1, 1]), np.array([1, 0]), np.array([-1, -1, -1, 0])]
    mates = mates_tensor(tracks)
    assert mates.shape == (3, 3, 4)
    assert mates[0, 1].tolist() == [1, -1, 0, -1]  # track 0 is point 1 of source 1
    assert mates[0, 2].tolist() == [3, -1, -1, -1]
    assert mates[2, 0].tolist() == [-1, -1, -1, 0]
    assert (mates[torch.arange(3), torch.arange(3)] == -1).all()


def test_correlation_mixing_formula():
    # Two sources, 3 points each, 1 head, 2 target points. Point 0 of source 0 has mate 2 in
    # source 1; source 1's point 2 has mate 0 in source 0.
    probs = torch.tensor(
        [
            [[[0.9, 0.1], [0.5, 0.5], [0.3, 0.7]]],
            [[[0.6, 0.4], [0.2, 0.8], [0.1, 0.9]]],
        ]
    )
    conf = torch.tensor([[0.25, 0.9, 0.5], [0.3, 0.2, 0.75]])
    mates = torch.full((2, 2, 3), -1)
    mates[0, 1, 0] = 2
    mates[1, 0, 2] = 0
    affected = torch.tensor([[True, False, False], [False, False, True]])
    out = correlate(probs, conf, mates, affected)
    # alpha'_00 = 0.25 * (0.9, 0.1) + 0.75 * (0.1, 0.9) (one mate: its weight c_v / c_v = 1)
    expected = probs.clone()
    expected[0, 0, 0] = torch.tensor([0.25 * 0.9 + 0.75 * 0.1, 0.25 * 0.1 + 0.75 * 0.9])
    expected[1, 0, 2] = torch.tensor([0.75 * 0.1 + 0.25 * 0.9, 0.75 * 0.9 + 0.25 * 0.1])
    torch.testing.assert_close(out, expected, atol=1e-7, rtol=0)
    # Three views: the mates are weighted by their confidences.
    probs3 = torch.tensor([[[[1.0, 0.0]]], [[[0.0, 1.0]]], [[[0.5, 0.5]]]])
    conf3 = torch.tensor([[0.5], [0.2], [0.6]])
    mates3 = torch.full((3, 3, 1), -1)
    mates3[0, 1, 0] = mates3[0, 2, 0] = 0
    out3 = correlate(probs3, conf3, mates3, torch.tensor([[True], [False], [False]]))
    mix = (
        0.5 * torch.tensor([1.0, 0.0]) + 0.5 * (0.2 * probs3[1, 0, 0] + 0.6 * probs3[2, 0, 0]) / 0.8
    )
    torch.testing.assert_close(out3[0, 0, 0], mix, atol=1e-7, rtol=0)
    torch.testing.assert_close(out3[1:], probs3[1:])


def test_correlated_cross_attention_matches_full_probabilities(group):
    """The forward's row-subset computation equals mixing the full distributions."""
    torch.manual_seed(0)
    block = group["lightglue"].transformers[3].cross_attn
    m, n, t = 3, 20, 15
    x_s, x_t = torch.randn(m, n, 256), torch.randn(m, t, 256)
    mates = torch.full((m, m, n), -1)
    mates[0, 1, :5], mates[1, 0, torch.arange(5)] = torch.arange(5), torch.arange(5)
    mates[0, 2, 3], mates[2, 0, 7] = 7, 3
    conf = torch.rand(m, n)
    affected = (conf < 0.7) & (mates >= 0).any(1)
    assert affected.sum() >= 2
    with torch.no_grad():
        everything = _Kept(None, False)
        got_s, got_t = CoMatcher._correlated_cross(
            block, x_s, x_t, x_s, x_t, everything, everything, None, mates, conf, affected
        )
        qk_s, _ = block.project(x_s)
        qk_t, v_t = block.project(x_t)
        probs = correlate(block.attention_probs(qk_s, qk_t), conf, mates, affected)
        ref_s = block.update(x_s, block.aggregate(probs, v_t))
        _, ref_t = block(x_s, x_t)
    torch.testing.assert_close(got_s, ref_s, atol=1e-5, rtol=0)
    torch.testing.assert_close(got_t, ref_t, atol=1e-5, rtol=0)


def test_correlated_cross_attention_over_pruned_points(group):
    """With points pruned per pair, a mixed distribution is the mates' distributions over their
    own copies' points in play, restricted to u's copy's points in play and renormalised."""
    torch.manual_seed(1)
    block = group["lightglue"].transformers[3].cross_attn
    m, n, t = 3, 20, 15
    x_s, x_t = torch.randn(m, n, 256), torch.randn(m, t, 256)
    keep_s, keep_t = torch.rand(m, n) < 0.8, torch.rand(m, t) < 0.7
    keep_t[:, 0] = True
    mates = torch.full((m, m, n), -1)
    mates[0, 1, :8], mates[1, 0, :8] = torch.arange(8), torch.arange(8)
    mates[0, 2, :8], mates[2, 0, :8] = torch.arange(8), torch.arange(8)
    mates = _mates_in_play(mates, keep_s)
    conf = torch.rand(m, n)
    affected = (conf < 0.7) & (mates >= 0).any(1) & keep_s
    assert affected.sum() >= 2 and (~keep_t).any(1).all()
    ks, kt = _Kept(keep_s, True), _Kept(keep_t, True)
    with torch.no_grad():
        got_s, got_t = CoMatcher._correlated_cross(
            block,
            x_s,
            x_t,
            ks.take(x_s, None),
            kt.take(x_t, None),
            ks,
            kt,
            keep_t,
            mates,
            conf,
            affected,
        )
        qk_s, _ = block.project(x_s)
        qk_t, v_t = block.project(x_t)
        probs = correlate(block.attention_probs(qk_s, qk_t, keep_t), conf, mates, affected)
        probs = probs * keep_t[:, None, None, :]
        probs = probs / probs.sum(-1, keepdim=True)
        ref_s = block.update(x_s, block.aggregate(probs, v_t))
        _, ref_t = block(x_s, x_t, keep_s, keep_t)
    real_s = ks.mask[..., None].expand_as(got_s)
    torch.testing.assert_close(got_s[real_s], ks.take(ref_s, None)[real_s], atol=1e-5, rtol=0)
    real_t = kt.mask[..., None].expand_as(got_t)
    torch.testing.assert_close(got_t[real_t], kt.take(ref_t, None)[real_t], atol=1e-5, rtol=0)
    # The renormalisation mattered: mixed rows put mass on points pruned from their own copy.
    raw = correlate(block.attention_probs(qk_s, qk_t, keep_t), conf, mates, affected)
    lost = (raw * ~keep_t[:, None, None, :]).sum(-1)  # (M, H, N)
    view, point = affected.nonzero(as_tuple=True)
    assert lost[view, :, point].max() > 1e-3


def test_target_cross_ignores_points_pruned_from_other_copies():
    torch.manual_seed(0)
    block = TargetCrossBlock(32, 4, gate_init=0.5).eval()
    x = torch.randn(3, 6, 32)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[1, 2] = False  # point 2 left copy 1
    with torch.no_grad():
        got = block.message(x, mask=mask)
        without_copy1 = block.message(x[[0, 2]])
        plain = block.message(x)
    # For point 2, copy 0 hears only copy 2, as if copy 1 were not there; other points hear both.
    torch.testing.assert_close(got[0, 2], without_copy1[0, 2], atol=1e-6, rtol=0)
    torch.testing.assert_close(got[0, [0, 1, 3, 4, 5]], plain[0, [0, 1, 3, 4, 5]])
    assert not torch.allclose(got[0, 2], plain[0, 2], atol=1e-4)
    # A point pruned from every other copy gets no message.
    mask[:, 4] = False
    mask[0, 4] = True
    with torch.no_grad():
        msg = block.message(x, mask=mask)
        zero = block.out_proj(torch.zeros(32))
    torch.testing.assert_close(msg[0, 4], zero)


def test_pruning_with_gates_and_correlation(group):
    """A trained-like model (non-zero gates, correlation) prunes, and pruned points never match."""
    sources, target = group["sources"], group["target"]
    model = CoMatcher(theta=(0.95, 0.99)).eval()
    set_gates(model, 0.1)
    data = group_inputs(target, sources, group["tracks"])
    pred = run(model, data)
    unpruned = run(CoMatcher(theta=(0.95, 0.99), width_confidence=-1).eval(), data)
    assert "kept_s" not in unpruned
    kept_s, kept_t = pred["kept_s"], pred["kept_t"]
    assert (~kept_s & data["mask_s"]).any() and (~kept_t).any()
    assert (pred["matches0"][~kept_s] == -1).all() and (pred["matches1"][~kept_t] == -1).all()
    # Out of play in the log assignment: -inf, and surely unmatched (log 0) in the dustbin.
    log = pred["log_assignment"]
    for k in range(len(sources)):
        gone_s, gone_t = ~kept_s[k], ~kept_t[k]
        assert torch.isinf(log[k, :-1, :-1][gone_s]).all()
        assert torch.isinf(log[k, :-1, :-1][:, gone_t]).all()
        assert (log[k, :-1, -1][gone_s] == 0).all() and (log[k, -1, :-1][gone_t] == 0).all()
        inner = log[k, :-1, :-1][kept_s[k]][:, kept_t[k]]
        assert torch.isfinite(inner).all() and (log[k, :-1, -1][kept_s[k]] < 0).all()
    # Pruning removes the unmatchable: most matches survive it.
    same = (pred["matches0"] == unpruned["matches0"]) & (unpruned["matches0"] > -1)
    assert same.sum() >= 0.9 * (unpruned["matches0"] > -1).sum()


def test_batched_pass_equals_pair_by_pair(group, monkeypatch):
    """On the CPU inference runs the two-view blocks pair by pair; the batched, masked path that
    other devices use gives the same matches (pruning, correlation and gates on)."""
    import groupmatch.models.comatcher as comatcher

    data = group_inputs(group["target"], group["sources"], group["tracks"])
    model = CoMatcher(theta=(0.95, 0.99)).eval()
    set_gates(model, 0.1)
    per_pair = run(model, data)
    monkeypatch.setattr(comatcher, "_per_pair", lambda x: False)
    batched = run(model, data)
    assert torch.equal(per_pair["stops"], batched["stops"])
    assert torch.equal(per_pair["kept_s"], batched["kept_s"])
    same = per_pair["matches0"] == batched["matches0"]
    assert same.all()
    # float32: masked attention over padded batches rounds differently from exact subsets
    torch.testing.assert_close(
        per_pair["matching_scores0"], batched["matching_scores0"], atol=1e-4, rtol=0
    )


def test_outputs_do_not_depend_on_the_thread_count(group):
    """Byte-identical matches and scores with 1 and 2 threads (pruning leaves point counts for
    which torch's matrix-vector kernel rounds differently per thread count; the heads avoid it)."""
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    model = CoMatcher().eval()
    lightglue = LightGlue().eval()
    source, target = group["sources"][1], group["target"]
    results = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        try:
            pred = run(model, data)
            ref = lightglue_pair(lightglue, source, target, torch.float32)
        finally:
            torch.set_num_threads(1)
        results.append((pred, ref))
    (a, ra), (b, rb) = results
    assert not a["kept_s"][:, :200].all()  # pruning happened
    for key in ("matches0", "matching_scores0", "matching_scores1", "stops", "kept_s"):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(ra["matching_scores0"], rb["matching_scores0"])


def test_source_cross_geometric_constraint():
    torch.manual_seed(0)
    m, n, d = 3, 12, 32
    block = SourceCrossBlock(d, 4).eval()
    lightglue = LightGlue(weights=False, descriptor_dim=d, num_heads=4, n_layers=1)
    x = torch.randn(m, n, d)
    enc = lightglue.posenc(torch.rand(m, n, 2) * 2 - 1)
    mates = torch.full((m, m, n), -1)
    mates[0, 1, :6] = torch.randperm(n)[:6]
    mates[2, 0, 4:9] = torch.arange(5)
    mask = torch.ones(m, n, dtype=torch.bool)
    mask[1, 10:] = False
    with torch.no_grad():
        got = block.message(x, enc, mask, mates, geometric=True)
        plain = block.message(x, enc, mask, mates, geometric=False)
        q, k, v = block.qkv(x)
        expected = torch.zeros(m, 4, n, d // 4)
        for i in range(m):
            for j in range(m):
                if i == j:
                    continue
                w = mates[i, j]
                rot_q = apply_rotary(enc[:, j : j + 1, :, w.clamp(min=0)], q[i : i + 1])[0]
                rot_k = apply_rotary(enc[:, j : j + 1], k[j : j + 1])[0]
                logits = (
                    torch.where(
                        (w >= 0)[None, :, None], rot_q @ rot_k.transpose(-1, -2), q[i] @ k[j].mT
                    )
                    / (d // 4) ** 0.5
                )
                logits = logits.masked_fill(~mask[j][None, None], -float("inf"))
                expected[i] += logits.softmax(-1) @ v[j] / (m - 1)
        expected = block.out_proj(expected.transpose(1, 2).flatten(-2))
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
    # Rows with a mate change; source 1 has no mates, so its rows are the plain ones.
    assert (got[0, :6] - plain[0, :6]).abs().amax() > 1e-3
    torch.testing.assert_close(got[1], plain[1], atol=1e-6, rtol=0)


def test_nearest_points_itself_first_and_padding():
    kpts = torch.tensor([[[0.0, 0], [10, 0], [1, 0], [3, 0]]])
    mask = torch.tensor([[True, True, True, False]])
    # point 3 is padding: never a neighbour (its own row is never read)
    assert nearest_points(kpts, mask, 3).tolist() == [[[0, 2, 1], [1, 2, 0], [2, 0, 1], [2, 0, 1]]]
    # fewer real points than K: -1
    assert nearest_points(kpts, mask, 4)[0, 0].tolist() == [0, 2, 1, -1]


@pytest.mark.parametrize("k", [3, 1])  # K = 1: the mates-only form (no rotation, fewer rows)
def test_source_cross_window_against_explicit_loops(k):
    torch.manual_seed(0)
    m, n, d, heads = 3, 12, 32, 4
    block = SourceCrossBlock(d, heads).eval()
    lightglue = LightGlue(weights=False, descriptor_dim=d, num_heads=heads, n_layers=1)
    x = torch.randn(m, n, d)
    kpts = torch.rand(m, n, 2) * 100
    enc = lightglue.posenc(kpts / 50 - 1)
    mates = torch.full((m, m, n), -1)
    mates[0, 1, :6] = torch.randperm(n)[:6]
    mates[0, 2, 3:8] = torch.randperm(n)[:5]
    mates[2, 0, 4:9] = torch.arange(5)
    keys_ok = torch.ones(m, n, dtype=torch.bool)
    keys_ok[1, 10:] = False  # e.g. pruned: no keys
    neighbors = nearest_points(kpts, None, k)
    dh = d // heads
    with torch.no_grad():
        for geometric in (True, False):
            got = block.window_message(x, enc, mates, neighbors, geometric, mask=keys_ok)
            q, kk, v = block.qkv(x)
            rows = torch.nonzero((mates >= 0).any(1), as_tuple=True)
            expected = []
            for i, u in zip(*rows, strict=True):
                logits, values = [], []
                for j in range(m):
                    w = int(mates[i, j, u])
                    if j == i or w < 0:
                        continue
                    near = [int(z) for z in neighbors[j, w] if keys_ok[j, z]]
                    qu, kj = q[i, :, u], kk[j][:, near]  # (H, Dh), (H, K, Dh)
                    if geometric:
                        qu = apply_rotary(enc[:, j, :, w], qu)
                        kj = apply_rotary(enc[:, j, :, near], kj)
                    logits.append(torch.einsum("hd,hkd->hk", qu, kj) / dh**0.5)
                    values.append(v[j][:, near])
                logits, values = torch.cat(logits, 1), torch.cat(values, 1)  # one softmax
                out = torch.einsum("hk,hkd->hd", logits.softmax(-1), values)
                expected.append(out.flatten() if logits.shape[1] else torch.zeros(d))
            expected = block.out_proj(torch.stack(expected))
            torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
        # forward: only tracked points change; mate-less source 1 and untracked points stay
        with torch.no_grad():
            block.gate.fill_(0.5)
        out = block(x, enc, None, mates, True, None, neighbors)
        tracked = (mates >= 0).any(1)
        assert torch.equal(out[~tracked], x[~tracked])
        assert (out[tracked] - x[tracked]).abs().amax(1).min() > 1e-4
        # an inactive source is not updated
        active = torch.tensor([False, True, True])
        out = block(x, enc, None, mates, True, active, neighbors)
        assert torch.equal(out[0], x[0]) and not torch.equal(out[2], x[2])


@pytest.mark.parametrize("m", [1, 2])
def test_mates_only_source_cross_without_a_mate_sends_a_zero_message(m):
    """Rows asked for without any mate (M = 1: no other view at all) get out_proj(0)."""
    torch.manual_seed(0)
    block = SourceCrossBlock(32, 4).eval()
    x = torch.randn(m, 5, 32)
    mates = torch.full((m, m, 5), -1)
    if m == 2:
        mates[0, 1, 2], mates[1, 0, 4] = 4, 2  # point 2 of view 0 has a mate; point 1 has none
    rows = (torch.tensor([0, 0]), torch.tensor([1, 2]))
    with torch.no_grad():
        out = block._mates_message(x, mates, rows, None)
        zero = block.out_proj(torch.zeros(32))
        torch.testing.assert_close(out[0], zero)
        if m == 2:  # the row with a mate: its mate's value, the only key
            _, _, v = block.qkv(x)
            torch.testing.assert_close(out[1], block.out_proj(v[1, :, 4].flatten()))


def test_comatcher_with_source_window_runs_blocks_and_trains(group):
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    windowed = CoMatcher(source_window=8, **NO_ADAPT).eval()
    full = copy.deepcopy(windowed)
    for block in full.source_cross:
        block.window.fill_(0)
    set_gates(windowed, 0.3)
    set_gates(full, 0.3)
    got, paper = run(windowed, data), run(full, data)
    untrained = run(CoMatcher(source_window=8, **NO_ADAPT).eval(), data)

    def differ(a, b):  # padded rows are -inf in both
        return float((a["log_assignment"] - b["log_assignment"]).nan_to_num(0).abs().amax())

    assert differ(got, untrained) > 1e-3 and differ(got, paper) > 1e-3
    # adaptive depth and width pruning run with it too
    adaptive = copy.deepcopy(windowed)
    adaptive.conf.update(depth_confidence=0.95, width_confidence=0.99)
    assert run(adaptive, data)["matches0"].shape == got["matches0"].shape
    # gradients reach the block's parameters
    model = CoMatcher(source_window=8, gate_init=0.1, **NO_ADAPT).train()
    model(data)["log_assignment"].nan_to_num(neginf=0).sum().backward()
    grad = model.source_cross[0].to_qkv.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    with pytest.raises(GroupmatchError, match="source_window"):
        CoMatcher(source_window=-1)


def test_source_window_travels_with_the_weights(tmp_path):
    path = tmp_path / "mv.pt"
    state = CoMatcher(source_window=1).multiview_state_dict()
    torch.save(state, path)
    assert [int(b.window) for b in CoMatcher(mv_weights=path).source_cross] == [1] * 9
    # a file from before the windows keeps the model's own (the paper's full attention)
    torch.save({k: v for k, v in state.items() if not k.endswith(".window")}, path)
    assert [int(b.window) for b in CoMatcher(mv_weights=path).source_cross] == [0] * 9


def test_compact_weights_hold_only_the_layers_whose_blocks_act(tmp_path, group):
    torch.manual_seed(0)
    model = CoMatcher(source_window=1, gate_init=0.0).eval()
    with torch.no_grad():
        for i in (1, 2):
            model.source_cross[i].gate.normal_(0, 0.3)
        model.target_cross[2].gate.normal_(0, 0.3)  # a layer is kept if either block acts
    state = model.multiview_state_dict(compact=True)
    assert state["multiview_layers"].tolist() == [1, 2]
    layers = {int(k.split(".")[1]) for k in state if k.startswith(("source_", "target_"))}
    assert layers == {1, 2} and any(k.startswith("token_confidence.") for k in state)
    path = tmp_path / "mv.pt"
    torch.save(state, path)
    # a model whose other layers act (random gates) gets them zeroed: the file has no blocks there
    loaded = CoMatcher(mv_weights=path, gate_init=0.2).eval()
    assert [bool(b.gate.any()) for b in loaded.source_cross] == [False, True, True] + [False] * 6
    assert [bool(b.gate.any()) for b in loaded.target_cross] == [False, False, True] + [False] * 6
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    assert torch.equal(run(loaded, data)["matches0"], run(model, data)["matches0"])
    # a layer missing from a file that lists it, or a layer the model lacks: errors
    torch.save({k: v for k, v in state.items() if not k.startswith("target_cross.1.")}, path)
    with pytest.raises(GroupmatchError, match="missing"):
        CoMatcher(mv_weights=path)
    torch.save({**state, "multiview_layers": torch.tensor([1, 9])}, path)
    with pytest.raises(GroupmatchError, match="list layers"):
        CoMatcher(mv_weights=path)
    # the depth threshold chosen for the file's heads travels with it; an explicit one wins
    assert state["multiview_depth_confidence"].item() == pytest.approx(0.95)
    deeper = CoMatcher(source_window=1, gate_init=0.0, depth_confidence=0.98)
    deeper.load_state_dict(model.state_dict())
    torch.save(deeper.multiview_state_dict(compact=True), path)
    assert CoMatcher(mv_weights=path).conf["depth_confidence"] == pytest.approx(0.98)
    assert CoMatcher(mv_weights=path, depth_confidence=0.9).conf["depth_confidence"] == 0.9


def test_multiview_blocks_and_correlation_change_the_output(group):
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    base = run(CoMatcher({"correlation": False, **FULL}).eval(), data)
    gated = CoMatcher({"correlation": False, **FULL}).eval()
    set_gates(gated, 0.5)
    out = run(gated, data)
    assert (out["log_assignment"] - base["log_assignment"]).abs()[
        :, :-1, :-1
    ].nan_to_num().max() > 0.1
    # Correlation with every point under the threshold mixes every point that has mates.
    corr = run(CoMatcher({"multiview": False, "theta": (1.0, 1.0), **FULL}).eval(), data)
    changed = (corr["matching_scores0"] - base["matching_scores0"]).abs() > 1e-4
    assert changed.sum() > 20
    # Points without mates in any source see only changed context through the target.
    assert corr["confidences"].shape == (8, 4, 256)


@pytest.mark.parametrize("width", [0.99, -1], ids=["pruning", "no-pruning"])
def test_skip_confident_pairs_leaves_those_pairs_to_lightglue(group, width):
    """0: every pair with a confident point is left to LightGlue after layer 0 (the shipped file
    has no blocks there): LightGlue's trunk, heads and depth threshold from layer 1 on; 1: no
    pair is ever confident enough, the default."""
    from groupmatch.models.weights import shipped_weight_path

    path = shipped_weight_path("comatcher_disk.pt")
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    conf = {"mv_weights": path, "width_confidence": width}
    default = run(CoMatcher(conf).eval(), data)
    left = run(CoMatcher({**conf, "skip_confident_pairs": 0.0}).eval(), data)
    never = run(CoMatcher({**conf, "skip_confident_pairs": 1.0}).eval(), data)
    # the file's layer-0 head, then LightGlue's heads and threshold, no multi-view parts
    bare = CoMatcher({**conf, "multiview": False, "correlation": False, "depth_confidence": 0.95})
    for k in range(1, len(bare.token_confidence)):
        bare.token_confidence[k].load_state_dict(bare.lightglue.token_confidence[k].state_dict())
    bare = run(bare.eval(), data)
    assert (bare["stops"] > 1).all() and (left["stops"] > 1).all()  # layer 0's threshold: unused
    assert not torch.equal(default["matches0"], left["matches0"])  # the blocks do something
    for key in OUT_KEYS:
        assert torch.equal(left[key], bare[key]), key
        assert torch.equal(never[key], default[key]), key
    assert torch.equal(left["stops"], bare["stops"])


def test_target_cross_off_equals_its_gates_at_zero(group):
    """target_cross False: the shipped file's Source Cross runs, its Target Cross does not (the
    same outputs as that file with the Target Cross gates zeroed), and the outputs change."""
    from groupmatch.models.weights import shipped_weight_path

    conf = {"mv_weights": shipped_weight_path("comatcher_disk.pt"), "correlation": False}
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    full = run(CoMatcher(conf).eval(), data)
    off = run(CoMatcher({**conf, "target_cross": False}).eval(), data)
    zeroed = CoMatcher(conf).eval()
    with torch.no_grad():
        for block in zeroed.target_cross:
            block.gate.zero_()
    assert any(b.gate.any() for b in zeroed.source_cross)
    zeroed = run(zeroed, data)
    for key in OUT_KEYS:
        assert torch.equal(off[key], zeroed[key]), key
    assert not torch.equal(off["log_assignment"], full["log_assignment"])


def test_geometric_switch_changes_trained_model(group):
    data = group_inputs(group["target"], group["sources"], group["tracks"])
    model = CoMatcher({"correlation": False}).eval()
    set_gates(model, 0.5)
    geo = run(model, data)
    model.conf["geometric"] = False
    plain = run(model, data)
    diff = (geo["log_assignment"] - plain["log_assignment"])[:, :-1, :-1].nan_to_num()
    assert diff.abs().max() > 1e-3


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5])
def test_group_sizes_and_padding(group, m):
    """Any M runs; padded points never match and do not change real points' results."""
    sources = (group["sources"] + [subset(group["sources"][0], 150)])[:m]
    tracks = (group["tracks"] + [group["tracks"][0][:150]])[:m]
    model = CoMatcher({"theta": (0.95, 0.99)}).eval()
    set_gates(model, 0.3)
    data = group_inputs(group["target"], sources, tracks)
    pred = run(model, data)
    n = data["keypoints_s"].shape[1]
    assert pred["matches0"].shape == (m, n) and pred["log_assignment"].shape == (m, n + 1, 257)
    # Extra padding with garbage positions and descriptors.
    pad = 17
    padded = dict(data)
    padded["keypoints_s"] = torch.cat([data["keypoints_s"], torch.rand(m, pad, 2) * 500], 1)
    padded["descriptors_s"] = torch.cat([data["descriptors_s"], torch.randn(m, pad, 128)], 1)
    padded["mask_s"] = torch.cat([data["mask_s"], torch.zeros(m, pad, dtype=torch.bool)], 1)
    padded["mates"] = torch.cat([data["mates"], torch.randint(0, n, (m, m, pad))], 2)
    out = run(model, padded)
    assert (out["matches0"][:, n:] == -1).all() and (out["matching_scores0"][:, n:] == 0).all()
    assert not (out["matches1"] >= n).any()
    for k, f in enumerate(sources):
        nk = len(f["keypoints"])
        assert (pred["matches0"][k, nk:] == -1).all()
        assert torch.equal(out["matches0"][k, :nk], pred["matches0"][k, :nk])
        torch.testing.assert_close(
            out["matching_scores0"][k, :nk], pred["matching_scores0"][k, :nk], atol=1e-4, rtol=0
        )
        assert (pred["matches0"][k] > -1).sum() > 20


def test_empty_images_and_no_tracks(group):
    model = CoMatcher().eval()
    set_gates(model, 0.3)
    s, t = group["sources"], group["target"]
    # A source without keypoints among others, and no tracks at all.
    result = match_group(model, t, [s[0], subset(s[1], 0), s[2]], None)
    assert result[1][0].shape == (0, 2) and len(result[0][0]) > 40 and len(result[2][0]) > 40
    dense = match_group_matches0(model, t, [s[0], subset(s[1], 0), s[2]], None)
    assert dense[0][0].dtype == np.int32 and dense[0][0].shape == (256,)
    assert np.array_equal(np.flatnonzero(dense[0][0] > -1), result[0][0][:, 0])
    # A target without keypoints, and sources all empty.
    for target, sources in ((subset(t, 0), s[:2]), (t, [subset(s[0], 0), subset(s[1], 0)])):
        out = match_group(model, target, sources, None)
        assert all(m.shape == (0, 2) and sc.shape == (0,) for m, sc in out)
    assert match_group(model, t, [], None) == []
    with pytest.raises(GroupmatchError, match="track ids"):
        match_group(model, t, s[:2], [np.zeros(3, np.int64), np.zeros(3, np.int64)])


def test_multiview_state_dict_round_trip(tmp_path):
    torch.manual_seed(0)
    model = CoMatcher(gate_init=0.1)
    state = model.multiview_state_dict()
    prefixes = ("source_cross.", "target_cross.", "token_confidence.")
    assert state and all(k.startswith(prefixes) for k in state)
    assert len([k for k in state if k.endswith(".gate")]) == 18
    # CoMatcher's own confidence heads start as copies of LightGlue's
    heads = [k for k in state if k.startswith("token_confidence.")]
    assert len(heads) == 16
    lg_state = model.lightglue.state_dict()
    assert all(torch.equal(state[k], lg_state[k]) for k in heads)
    assert torch.equal(state["source_cross.0.gate"], torch.full((256,), 0.1))
    path = tmp_path / "mv.pth"
    torch.save(state, path)
    loaded = CoMatcher(mv_weights=str(path))
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())
    assert torch.equal(
        loaded.lightglue.transformers[2].self_attn.Wqkv.weight,
        model.lightglue.transformers[2].self_attn.Wqkv.weight,
    )
    torch.save({**state, "extra": torch.zeros(1)}, path)
    with pytest.raises(GroupmatchError, match="unexpected"):
        CoMatcher(mv_weights=str(path))
    # A file of trained heads replaces LightGlue's; a file from before the heads keeps them.
    state["token_confidence.3.token.0.bias"] = torch.tensor([2.5])
    torch.save(state, path)
    assert CoMatcher(mv_weights=str(path)).token_confidence[3].token[0].bias.item() == 2.5
    # own_confidence=False (the ablation) keeps LightGlue's heads but the file's blocks
    ablated = CoMatcher(mv_weights=str(path), own_confidence=False)
    lg_bias = ablated.lightglue.token_confidence[3].token[0].bias
    assert torch.equal(ablated.token_confidence[3].token[0].bias, lg_bias)
    assert lg_bias.item() != 2.5
    assert torch.equal(ablated.source_cross[0].gate, torch.full((256,), 0.1))
    old = {k: v for k, v in state.items() if not k.startswith("token_confidence.")}
    torch.save(old, path)
    loaded = CoMatcher(mv_weights=str(path))
    assert torch.equal(
        loaded.token_confidence[3].token[0].bias, loaded.lightglue.token_confidence[3].token[0].bias
    )
    del state["token_confidence.3.token.0.bias"]  # some heads but not all: an error
    torch.save(state, path)
    with pytest.raises(GroupmatchError, match="missing"):
        CoMatcher(mv_weights=str(path))


def test_conf_checks():
    assert theta_schedule((0.5, 0.9), 9) == pytest.approx([0.0, *np.linspace(0.5, 0.9, 8)])
    assert theta_schedule([0.1] * 8, 9)[1:] == [0.1] * 8
    assert CoMatcher().theta == pytest.approx([0.0, *np.linspace(0.8, 0.95, 8)])  # rising
    model = CoMatcher(theta="lightglue")  # LightGlue's threshold of the head that scored them
    assert model.theta[1:] == pytest.approx(model.lightglue.confidence_thresholds[:8])
    assert model.theta[1] == pytest.approx(0.9) and 0.8 < model.theta[8] < 0.81
    with pytest.raises(GroupmatchError, match="theta"):
        theta_schedule([0.1, 0.2, 0.3], 9)
    with pytest.raises(GroupmatchError, match="unknown CoMatcher options: gates"):
        CoMatcher(gates=1)


def test_the_pipeline_default_loads_the_shipped_file_and_untrained_zeroes_the_gates():
    from groupmatch.config import UNTRAINED, load_config
    from groupmatch.models.weights import shipped_weight_path
    from groupmatch.pipeline import make_comatcher

    trained = make_comatcher(load_config(None, {"device": "cpu"}))
    # the shipped file (version 3, docs/MODEL_CARD.md): blocks in layers 1-2, the local Source
    # Cross over track mates, and CoMatcher's own trained confidence heads
    acting = [i for i, b in enumerate(trained.source_cross) if b.gate.any()]
    assert acting == [1, 2] and all(trained.target_cross[i].gate.any() for i in acting)
    assert [int(trained.source_cross[i].window) for i in acting] == [1, 1]
    own, lg = trained.token_confidence[1], trained.lightglue.token_confidence[1]
    assert not torch.equal(own.token[0].weight, lg.token[0].weight)
    # its adaptive-depth threshold, the highest under the cost criterion on the tuning split
    assert trained.conf["depth_confidence"] == 0.95
    # with the multi-view correlation, as it was trained; matcher.correlation turns it off
    assert trained.conf["correlation"] is True
    off = make_comatcher(load_config(None, {"device": "cpu", "matcher": {"correlation": False}}))
    assert off.conf["correlation"] is False
    assert trained.conf["target_cross"] is True
    off = make_comatcher(load_config(None, {"device": "cpu", "matcher": {"target_cross": False}}))
    assert off.conf["target_cross"] is False
    path = str(shipped_weight_path("comatcher_disk.pt"))
    given = make_comatcher(load_config(None, {"device": "cpu", "matcher": {"weights": path}}))
    state = trained.multiview_state_dict(compact=True)  # layers without blocks: random, unused
    assert all(torch.equal(v, state[k]) for k, v in given.multiview_state_dict(True).items())
    untrained = make_comatcher(
        load_config(None, {"device": "cpu", "matcher": {"weights": UNTRAINED}})
    )
    blocks = [*untrained.source_cross, *untrained.target_cross]
    assert all(not b.gate.any() for b in blocks) and untrained.conf["correlation"]
    assert untrained.conf["depth_confidence"] == 0.95
    own, lg = untrained.token_confidence[1], untrained.lightglue.token_confidence[1]
    assert torch.equal(own.token[0].weight, lg.token[0].weight)  # LightGlue's heads


def test_untrained_weights_are_for_comatcher_only():
    from groupmatch.config import load_config

    with pytest.raises(GroupmatchError) as err:
        load_config(None, {"matcher": {"type": "lightglue", "weights": "untrained"}})
    assert str(err.value) == (
        "command line: matcher.weights must be a file with matcher.type lightglue ('untrained' "
        "is for comatcher), got 'untrained'"
    )


def test_shipped_weights_beat_lightglue_on_a_repetitive_group(tmp_path):
    """The shipped file on a repetitive synthetic scene (identical textured objects), with
    intra-group tracks from LightGlue as the pipeline builds them: far more of its matches are
    right than LightGlue's; untrained, CoMatcher is LightGlue (so a file that silently did not
    load would fail here)."""
    from groupmatch.features import extract_image
    from groupmatch.features.disk import DISK
    from groupmatch.images import read_image
    from groupmatch.models.lightglue import match_pair
    from groupmatch.models.weights import shipped_weight_path
    from groupmatch.synthetic import synthesize
    from groupmatch.synthetic.geometry import load_ground_truth, project_keypoints

    synthesize(tmp_path, num_images=4, seed=7, preset="repetitive", size=(640, 480))
    gt = load_ground_truth(tmp_path)
    names = sorted(p.name for p in (tmp_path / "images").iterdir())
    extractor = DISK({"max_keypoints": 512}, device="cpu")
    feats = [extract_image(extractor, read_image(tmp_path / "images" / n), None) for n in names]
    target, sources = 1, [0, 2, 3]
    tracks, _ = connect_group([feats[s] for s in sources], LightGlueMatcher({}, device="cpu"))

    def correct_and_total(per_source: list[np.ndarray]) -> tuple[int, int]:
        g1 = gt[names[target]]
        correct = 0
        for s, m in zip(sources, per_source, strict=True):
            g0 = gt[names[s]]
            x0, x1 = feats[s]["keypoints"][m[:, 0]], feats[target]["keypoints"][m[:, 1]]
            proj, visible = project_keypoints(
                x0,
                g0["depth"](),
                g0["K"],
                g0["R"],
                g0["t"],
                g1["K"],
                g1["R"],
                g1["t"],
                g1["depth"](),
            )
            correct += int((visible & (np.linalg.norm(proj - x1, axis=1) < 3)).sum())
        return correct, sum(len(m) for m in per_source)

    def comatcher(**conf) -> tuple[int, int]:
        model = CoMatcher(**conf).eval()
        out = match_group(model, feats[target], [feats[s] for s in sources], tracks)
        return correct_and_total([m for m, _ in out])

    lg = correct_and_total(
        [match_pair(LightGlue().eval(), feats[s], feats[target])[0] for s in sources]
    )
    trained = comatcher(mv_weights=shipped_weight_path("comatcher_disk.pt"))
    untrained = comatcher()
    precision = {
        k: 100 * c / t
        for k, (c, t) in {"lg": lg, "trained": trained, "untrained": untrained}.items()
    }
    assert lg[1] > 300 and precision["lg"] < 30  # the repetition fools pairwise matching
    assert precision["trained"] > precision["lg"] + 25 and trained[0] > 2 * lg[0]
    assert abs(precision["untrained"] - precision["lg"]) < 3
