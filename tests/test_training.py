"""Training of CoMatcher's multi-view modules: loss values, labels, resumable training."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from groupmatch.errors import GroupmatchError
from groupmatch.synthetic import synthesize
from groupmatch.synthetic.geometry import load_ground_truth, project_keypoints, true_matches
from groupmatch.training.batching import _remap
from groupmatch.training.losses import assignment_nll, confidence_bce, confidence_targets
from groupmatch.training.records import label_vectors, lookalike_groups
from groupmatch.training.train import CHECKPOINT, load_config, lr_factor, train


def test_assignment_nll_exact_value():
    # One pair, 3 source and 2 target points; entries are log-probabilities.
    p = torch.tensor(
        [
            [0.7, 0.1, 0.2],
            [0.2, 0.5, 0.3],
            [0.1, 0.1, 0.8],
            [0.3, 0.6, 0.0],
        ]
    )
    log = p.clamp(min=1e-30).log()[None]
    labels0 = torch.tensor([[0, 1, -1]])
    labels1 = torch.tensor([[0, -1]])  # target 0 matched (to source 0), target 1 unmatched
    expected = -(math.log(0.7) + math.log(0.5)) / 2 + 0.5 * (-math.log(0.8) - math.log(0.6))
    assert assignment_nll(log, labels0, labels1).item() == pytest.approx(expected, rel=1e-6)
    # Without unmatched labels the negative terms vanish; ignored sources add nothing.
    none = assignment_nll(log, torch.tensor([[0, -2, -2]]), torch.tensor([[-2, -2]]))
    assert none.item() == pytest.approx(-math.log(0.7), rel=1e-6)


def test_confidence_targets_and_bce():
    # Layer estimate: source 0 -> target 0 (mutual), source 1 -> target 1 (mutual).
    layer = torch.full((1, 3, 3), -20.0)
    layer[0, 0, 0] = layer[0, 1, 1] = math.log(0.9)
    final_m0 = torch.tensor([[0, -1]])
    targets = confidence_targets([layer], final_m0, 0.1)
    assert targets.tolist() == [[[1.0, 0.0]]]
    conf = torch.tensor([[[0.8, 0.4]]])
    expected = -(math.log(0.8) + math.log(0.6)) / 2
    assert confidence_bce(conf, targets).item() == pytest.approx(expected, rel=1e-6)
    masked = confidence_bce(conf, targets, torch.tensor([[True, False]]))
    assert masked.item() == pytest.approx(-math.log(0.8), rel=1e-6)


def test_labels_from_true_matches_on_a_tiny_pair(tmp_path):
    scene = synthesize(tmp_path / "s", num_images=2, seed=3, preset="easy", size=(96, 72))
    gt = load_ground_truth(scene)
    a, b = gt["000.png"], gt["001.png"]
    da, db = a["depth"](), b["depth"]()
    grid = np.stack(np.meshgrid(np.arange(20, 80, 12), np.arange(16, 60, 12)), -1).reshape(-1, 2)
    kpts0 = grid.astype(np.float64) + 0.5
    proj, vis = project_keypoints(kpts0, da, a["K"], a["R"], a["t"], b["K"], b["R"], b["t"], db)
    # Keep points whose reprojection lies well inside image 1 and that are visible there.
    inside = vis & (proj[:, 0] > 8) & (proj[:, 0] < 88) & (proj[:, 1] > 8) & (proj[:, 1] < 64)
    kpts0, proj = kpts0[inside][:3], proj[inside][:3]
    assert len(kpts0) == 3
    # Target points: exact reprojection (match), 4 px off (ignored), and one far away.
    kpts1 = np.stack([proj[0], proj[1] + [4.0, 0.0], proj[2] + [40.0, 30.0]])
    kpts1[2] = np.clip(kpts1[2], 1, [95, 71])
    m, u0, u1 = true_matches(kpts0, kpts1, da, a["K"], a["R"], a["t"], b["K"], b["R"], b["t"], db)
    lab0, lab1 = label_vectors(m, u0, u1, 3, 3)
    assert lab0[0] == 0 and lab1[0] == 0
    assert lab0[1] == -2 and lab1[1] == -2
    assert lab0[2] == -1


def test_remap_drops_partners_to_ignored():
    labels = np.array([2, -1, 0, -2, 3])
    keep = np.array([0, 1, 2, 4])  # source keeps 4 of 5
    keep_other = np.array([0, 3])  # target keeps its points 0 and 3
    # 2 -> dropped partner: ignored; 0 -> new 0; 3 -> new 1.
    assert _remap(labels, keep, keep_other, 4).tolist() == [-2, -1, 0, 1]
    assert _remap(labels, None, None, 4).tolist() == labels.tolist()


def test_lr_schedule():
    assert lr_factor(0, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(10, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(100, 100, 10, 0.1) == pytest.approx(0.1)


def _tiny_config(tmp_path, out: str, **optim) -> str:
    """A config of a few steps on one tiny synthetic scene; ``optim`` settings override."""
    conf = {
        "data": {
            "root": str(tmp_path / "data"),
            "size": [128, 96],
            "images_per_scene": 4,
            "presets": ["easy"],
            "textures": None,
            "train_scenes": 1,
            "num_sources": [2, 2],
            "overlap": [0.05, 1.0],
            "features": {"type": "disk", "max_keypoints": 48, "resize_max": None},
            "max_keypoints": 32,
        },
        "optim": {"steps": 3, "warmup": 2, "lr": 1e-3, **optim},
        "train": {
            "out_dir": str(tmp_path / out),
            "checkpoint_every": 2,
            "val_every": 0,
            "log_every": 1,
            "num_threads": 1,
        },
    }
    path = tmp_path / f"{out}.yaml"
    path.write_text(yaml.safe_dump(conf))
    return path


def _edited_config_is_refused(path: Path) -> None:
    """A run resumes only under the settings it was trained with (it resumed in silence under
    an edited config); where its files are and how often it checkpoints may change."""
    from click.testing import CliRunner

    from groupmatch_cli.main import main

    conf = yaml.safe_load(path.read_text())
    edited = {**conf, "optim": {**conf["optim"], "lr": 5e-4}}
    edited["data"] = {**conf["data"], "overlap": [0.1, 1.0]}
    path.write_text(yaml.safe_dump(edited))
    result = CliRunner().invoke(main, ["train", "--config", str(path), "--quiet"])
    assert result.exit_code == 2, result.output
    checkpoint = Path(conf["train"]["out_dir"]) / CHECKPOINT
    assert result.output.strip().splitlines()[-1] == (
        f"error: {checkpoint} was trained with other settings (data.overlap, optim.lr): pass "
        "--restart to start over with these, or set another train.out_dir"
    )
    assert torch.load(checkpoint, weights_only=True)["step"] == 2  # untouched
    path.write_text(yaml.safe_dump({**conf, "train": {**conf["train"], "checkpoint_every": 1}}))


def test_training_resumes_to_the_same_weights(tmp_path):
    torch.use_deterministic_algorithms(True)
    try:
        straight = train(_tiny_config(tmp_path, "a"), progress=False)
        cfg_b = _tiny_config(tmp_path, "b")
        train(cfg_b, progress=False, stop_after=2)
        state_mid = torch.load(tmp_path / "b" / CHECKPOINT, weights_only=True)
        assert state_mid["step"] == 2
        _edited_config_is_refused(Path(cfg_b))
        resumed = train(cfg_b, progress=False)
    finally:
        torch.use_deterministic_algorithms(False)
    a = torch.load(tmp_path / "a" / CHECKPOINT, weights_only=True)
    b = torch.load(tmp_path / "b" / CHECKPOINT, weights_only=True)
    assert a["step"] == b["step"] == 3
    assert set(a["model"]) == set(b["model"])
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    # Training moved the gates off zero, so the comparison is not between untouched weights.
    assert any(a["model"][k].abs().sum() > 0 for k in a["model"] if k.endswith(".gate"))
    wa, wb = torch.load(straight, weights_only=True), torch.load(resumed, weights_only=True)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    settings = (".window", "multiview_layers", "multiview_depth_confidence")
    assert all(v.dtype == torch.float16 for k, v in wa.items() if not k.endswith(settings))
    # the export holds the layers whose blocks act (compact): here all, since all trained
    assert wa["multiview_layers"].tolist() == list(range(9))
    assert wa["multiview_depth_confidence"].item() == pytest.approx(0.95)
    assert all(int(v) == 0 for k, v in wa.items() if k.endswith(".window"))  # the paper's form
    steps = [r["step"] for r in map(yaml.safe_load, (tmp_path / "b" / "log.jsonl").open())]
    assert steps == [1, 2, 3]


def _random_group(seed: int) -> dict:
    """CoMatcher inputs of a target (24 points) and two sources (20), random labels."""
    from groupmatch.models.comatcher import group_inputs

    rng = np.random.default_rng(seed)

    def feats(n):
        return {
            "keypoints": rng.uniform(0, 100, (n, 2)).astype(np.float32),
            "descriptors": rng.normal(size=(n, 128)).astype(np.float32),
            "image_size": np.array([100, 100]),
        }

    data = group_inputs(feats(24), [feats(20), feats(20)], None)
    data["labels0"] = torch.from_numpy(rng.integers(-1, 24, (2, 20)))
    data["labels1"] = torch.full((2, 24), -1)
    return data


def test_confidence_bce_trains_comatchers_own_heads():
    from groupmatch.training.losses import comatcher_loss
    from groupmatch.training.model import build_model, forward_with_layers, set_trainable

    torch.manual_seed(0)
    data = _random_group(seed=0)
    model = build_model({})
    names = set_trainable(model)
    assert any(n.startswith("token_confidence.") for n in names)
    assert not any(n.startswith("lightglue.") for n in names)
    model.train()
    pred, layer_scores = forward_with_layers(model, data)
    conf = comatcher_loss(pred, layer_scores, data, alpha=1.0)["conf"]
    heads = list(model.token_confidence.parameters())
    grads = torch.autograd.grad(conf, heads)
    assert conf.item() > 0
    assert all(g.abs().sum() > 0 for g in grads)  # every layer's head gets a gradient


def test_pair_weights_set_each_pairs_share_of_the_group_loss():
    """Weights [1, 0] give pair 0's loss alone, [2, 2] the plain mean; the confidence term
    is weighted the same way."""
    from groupmatch.training.batching import pair_weights
    from groupmatch.training.losses import (
        assignment_nll,
        comatcher_loss,
        confidence_bce,
        confidence_targets,
    )
    from groupmatch.training.model import build_model, forward_with_layers

    torch.manual_seed(0)
    data = _random_group(seed=1)
    model = build_model({}).train()
    pred, layer_scores = forward_with_layers(model, data)
    per_pair = assignment_nll(pred["log_assignment"], data["labels0"], data["labels1"]).detach()
    targets = confidence_targets(layer_scores, pred["matches0"], 0.1)
    conf_pairs = confidence_bce(pred["confidences"], targets, data.get("mask_s")).detach()
    assert abs(float(per_pair[0] - per_pair[1])) > 1e-3  # the pairs' losses differ

    def loss(weights):
        w = None if weights is None else torch.tensor(weights)
        return comatcher_loss(pred, layer_scores, data, 1.0, pair_weights=w)

    first = loss([1.0, 0.0])
    assert float(first["nll"]) == pytest.approx(float(per_pair[0]), rel=1e-5)
    assert first["conf"].item() == pytest.approx(float(conf_pairs[0]), rel=1e-5)
    plain, doubled = loss(None), loss([2.0, 2.0])
    assert float(plain["nll"]) == pytest.approx(float(per_pair.mean()), rel=1e-5)
    assert doubled["total"].item() == pytest.approx(plain["total"].item(), rel=1e-5)
    with pytest.raises(ValueError, match=r"expected shape \(2,\), got \(3,\)"):
        loss([1.0, 1.0, 1.0])

    group = {"sources": [4, 7, 9], "lookalike": [False, True, False]}
    assert pair_weights(group, 0.25).tolist() == [1.0, 0.25, 1.0]
    assert pair_weights({"sources": [4, 7]}, 0.25).tolist() == [1.0, 1.0]  # no flags: synthetic


def test_distillation_labels_fill_only_the_ignored_keypoints():
    """A teacher's match counts between two ignored keypoints only; labelled keypoints and
    padding keep their labels out of the distillation term (-2)."""
    from groupmatch.training.losses import distillation_labels

    # one pair: 5 source keypoints (the last is padding), 4 target keypoints
    labels0 = torch.tensor([[0, -2, -2, -2, -2]])  # source 0 labelled -> target 0
    labels1 = torch.tensor([[0, -2, -1, -2]])  # target 2 labelled unmatched
    teacher0 = torch.tensor([[1, 3, 2, -1, -1]])  # 1->3 (both ignored), 2->2 (target labelled)
    teacher1 = torch.tensor([[-1, 0, 2, 1]])
    mask = torch.tensor([[True, True, True, True, False]])
    d0, d1 = distillation_labels(labels0, labels1, teacher0, teacher1, mask)
    assert d0.tolist() == [[-2, 3, -2, -1, -2]]
    # target 1's teacher partner is source 0 (labelled): ignored; target 3 <-> source 1
    assert d1.tolist() == [[-2, -2, -2, 1]]
    no_mask = distillation_labels(labels0, labels1, teacher0, teacher1)[0]
    assert no_mask.tolist() == [[-2, 3, -2, -1, -1]]


def test_distillation_term_adds_its_weight_times_the_ignored_keypoints_nll():
    from groupmatch.training.losses import comatcher_loss, distillation_labels
    from groupmatch.training.model import build_model, forward_with_layers

    torch.manual_seed(0)
    data = _random_group(seed=2)
    data["labels0"][:, ::2] = -2  # half the source keypoints ignored
    data["labels1"][:, ::2] = -2  # and half the target's
    model = build_model({}).train()
    pred, layer_scores = forward_with_layers(model, data)
    teacher0 = torch.from_numpy(np.random.default_rng(3).integers(-1, 24, (2, 20)))
    distill = distillation_labels(
        data["labels0"], data["labels1"], teacher0, torch.full((2, 24), -1)
    )
    ignored = data["labels0"] == -2
    to_ignored = (teacher0 >= 0) & (teacher0 % 2 == 0)
    assert ((distill[0] >= -1) == (ignored & ((teacher0 == -1) | to_ignored))).all()
    assert (distill[1] >= -1).sum() == 2 * 12 and (distill[0] >= 0).sum() > 0
    plain = comatcher_loss(pred, layer_scores, data)
    with_term = comatcher_loss(pred, layer_scores, data, distill=distill, distill_weight=0.5)
    expected = assignment_nll(pred["log_assignment"], *distill).mean()
    assert with_term["distill"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert with_term["total"].item() == pytest.approx(
        plain["total"].item() + 0.5 * expected.item(), rel=1e-5
    )
    assert plain["distill"].item() == 0.0


def test_training_distills_pairwise_lightglue_on_ignored_keypoints(tmp_path, monkeypatch):
    """With optim.distill_weight the loss gets labels from pairwise LightGlue's own matches
    on the ignored keypoints (the teacher: zero gates, frozen); without it no teacher runs."""
    import groupmatch.training.train as train_module
    from groupmatch.models.lightglue import LightGlue

    seen = []
    loss = train_module.comatcher_loss

    def recording_loss(*args):
        seen.append((args[2], args[7], args[8]))  # data, distill, distill_weight
        return loss(*args)

    def unlabelled_batch(*args):  # the synthetic labels reach nearly every keypoint
        data = batch(*args)
        data["labels0"][:], data["labels1"][:] = -2, -2
        return data

    batch = train_module.group_batch
    monkeypatch.setattr(train_module, "comatcher_loss", recording_loss)
    monkeypatch.setattr(train_module, "group_batch", unlabelled_batch)
    path = Path(
        _tiny_config(tmp_path, "d", steps=1, distill_weight=0.5, distill_kinds=["synthetic"])
    )
    conf = yaml.safe_load(path.read_text())
    train(path, progress=False)
    ((data, (d0, d1), weight),) = seen
    assert weight == 0.5
    # the labels are pairwise LightGlue's matches of this group's pairs (every keypoint is
    # ignored here; distillation_labels' test covers labelled ones)
    lightglue = LightGlue(depth_confidence=-1, width_confidence=-1).eval()
    m, n = data["keypoints_s"].shape[:2]
    for k in range(m):
        valid = data["mask_s"][k].bool()
        with torch.no_grad():
            out = lightglue(
                {
                    "keypoints0": data["keypoints_s"][k][valid][None],
                    "descriptors0": data["descriptors_s"][k][valid][None],
                    "image_size0": data["image_size_s"][k][None],
                    "keypoints1": data["keypoints_t"][None],
                    "descriptors1": data["descriptors_t"][None],
                    "image_size1": data["image_size_t"][None],
                }
            )
        assert (d0[k][valid] == out["matches0"][0]).all()  # every keypoint ignored: all of them
        assert (d0[k][valid] >= 0).sum() > 0 and (d0[k][~valid] == -2).all()
    log = [json.loads(line) for line in (Path(conf["train"]["out_dir"]) / "log.jsonl").open()]
    assert log[-1]["distill"] > 0
    conf["optim"]["distill_weight"] = 0
    path.write_text(yaml.safe_dump(conf))
    seen.clear()
    monkeypatch.setattr(train_module, "lightglue_teacher", None)  # would raise if called
    train(path, progress=False, resume=False)
    assert seen[0][1] is None
    seen.clear()
    conf["optim"]["distill_weight"] = -0.5
    path.write_text(yaml.safe_dump(conf))
    with pytest.raises(GroupmatchError, match="optim.distill_weight must be at least 0, got -0.5"):
        train(path, progress=False, resume=False)
    conf["optim"]["distill_weight"], conf["optim"]["distill_kinds"] = 0.5, ["real"]
    path.write_text(yaml.safe_dump(conf))
    message = (
        r"optim.distill_kinds \(real\) names no kind of group that data.mix draws "
        r"\(synthetic\): the distillation would never act"
    )
    with pytest.raises(GroupmatchError, match=message):
        train(path, progress=False, resume=False)
    conf["optim"]["distill_kinds"] = ["reel"]
    path.write_text(yaml.safe_dump(conf))
    message = r"optim.distill_kinds: unknown kind 'reel' \(expected synthetic, homography, real\)"
    with pytest.raises(GroupmatchError, match=message):
        train(path, progress=False, resume=False)
    assert not seen  # refused as the config is read


def test_training_weights_lookalike_pairs_by_the_setting(tmp_path, monkeypatch):
    import groupmatch.training.train as train_module

    seen = []
    weigh, loss = train_module.pair_weights, train_module.comatcher_loss

    def recording_weights(group, weight):
        seen.append(("weight", weight))
        return weigh(group, weight)

    def recording_loss(*args):
        seen.append(("loss", args[6].tolist()))  # pair_weights
        return loss(*args)

    monkeypatch.setattr(train_module, "pair_weights", recording_weights)
    monkeypatch.setattr(train_module, "comatcher_loss", recording_loss)
    path = Path(_tiny_config(tmp_path, "w", steps=1, lookalike_weight=0.25))
    conf = yaml.safe_load(path.read_text())
    train(path, progress=False)
    # once a group; synthetic groups have no look-alikes
    m = next(v for k, v in seen if k == "loss")
    assert seen == [("weight", 0.25), ("loss", m)] and m == [1.0] * len(m)
    conf["optim"]["lookalike_weight"] = -1
    path.write_text(yaml.safe_dump(conf))
    seen.clear()
    with pytest.raises(GroupmatchError, match="optim.lookalike_weight must be at least 0, got -1"):
        train(path, progress=False, resume=False)
    assert seen == []  # refused as the config is read


def test_homography_groups_have_exact_labels_and_tracks(tmp_path):
    import cv2

    from groupmatch.training.batching import load_scene
    from groupmatch.training.config import default_homography
    from groupmatch.training.homography import (
        apply_homography,
        build_photo_scene,
        homography_error,
    )

    rng = np.random.default_rng(0)
    photo = cv2.resize(rng.integers(0, 255, (40, 60, 3), dtype=np.uint8), (300, 200))
    cv2.imwrite(str(tmp_path / "photo.png"), photo)
    hconf = {**default_homography, "size": [160, 120], "views": 4, "min_matches": 5}
    hconf.update(noise=0.0, blur=0.0)
    features = {"type": "disk", "max_keypoints": 256, "resize_max": None}
    cache = build_photo_scene(
        tmp_path / "s", tmp_path / "photo.png", 3, {"num_sources": [2, 3]}, hconf, features
    )
    scene = load_scene(cache)
    assert scene["kind"] == "homography" and scene["groups"]
    H = scene["H"].numpy()
    kp = [f["keypoints"].numpy() for f in scene["features"]]
    checked = 0
    for g in scene["groups"]:
        t = g["target"]
        assert t not in g["sources"] and 2 <= len(g["sources"]) <= 3
        for s, lab0 in zip(g["sources"], g["labels0"], strict=True):
            lab0 = lab0.numpy()
            sel = np.flatnonzero(lab0 >= 0)
            assert len(sel) >= 5  # min_matches
            proj = apply_homography(H[t] @ np.linalg.inv(H[s]), kp[s][sel])
            assert np.linalg.norm(proj - kp[t][lab0[sel]], axis=1).max() < 3.0
            # the true homography from the labelled matches: corner error near zero
            assert homography_error(kp[s][sel], proj, H[s], H[t], (160, 120)) < 1e-3
            checked += len(sel)
        # tracks join sources' points that the warps say are the same photo point
        ids = [x.numpy() for x in g["track_ids"]]
        a, b = g["sources"][:2]
        shared = np.intersect1d(ids[0][ids[0] >= 0], ids[1][ids[1] >= 0])
        for track in shared[:20]:
            u, v = np.flatnonzero(ids[0] == track)[0], np.flatnonzero(ids[1] == track)[0]
            p = apply_homography(H[b] @ np.linalg.inv(H[a]), kp[a][[u]])[0]
            assert np.linalg.norm(p - kp[b][v]) < 3.0
    assert checked > 50
    # rebuilt from the cache, not recomputed
    assert (
        build_photo_scene(tmp_path / "s", tmp_path / "photo.png", 3, {}, hconf, features) == cache
    )


def test_late_trend_of_the_validation_curve():
    from groupmatch.training.curves import late_trend, trend_message

    def log(scores):  # validations every 100 steps, the last at step 1000
        return [{"step": 1000 - 100 * k, "val": {"score": s}} for k, s in enumerate(scores)][::-1]

    # the last fifth of 1000 steps holds steps 800, 900, 1000
    rising = late_trend(log([42.0, 41.0, 40.0, 0.0]), 1000)
    assert (rising["from"], rising["to"], rising["validations"]) == (800, 1000, 3)
    assert rising["slope_per_1000"] == pytest.approx(10.0)
    assert rising["change"] == pytest.approx(2.0)
    assert rising["noise"] == pytest.approx(0.0, abs=1e-9)
    assert rising["flat"] is False
    level = late_trend(log([40.0, 42.0, 40.0, 99.0]), 1000)
    assert level["change"] == pytest.approx(0.0, abs=1e-9)
    # residuals -2/3, 4/3, -2/3 about the line at 40 2/3, one degree of freedom
    assert level["noise"] == pytest.approx(math.sqrt(8 / 3))
    assert level["flat"] is True
    assert trend_message(rising) == (
        "validation over the last fifth (steps 800-1000, 3 validations): +10.00 a 1000 steps, "
        "+2.00 across, noise 0.00: not flat"
    )
    assert trend_message(level).endswith("0.00 across, noise 1.63: flat")
    assert late_trend(log([40.0, 42.0]), 1000) is None
    assert late_trend(log([40.0, 42.0, 40.0]), 2000) is None  # none in steps 1600-2000


def test_training_mixes_homography_groups_and_logs_curves(tmp_path, caplog):
    import json
    import logging

    import cv2

    from groupmatch.training.train import BEST, CURVES, STEP_EXPORT

    rng = np.random.default_rng(1)
    (tmp_path / "tex" / "bsds500").mkdir(parents=True)
    for k in range(2):
        photo = cv2.resize(rng.integers(0, 255, (30, 45, 3), dtype=np.uint8), (240, 160))
        cv2.imwrite(str(tmp_path / "tex" / "bsds500" / f"{k}.png"), photo)
    path = _tiny_config(tmp_path, "h")
    conf = yaml.safe_load(path.read_text())
    conf["data"].update(
        textures=str(tmp_path / "tex"),
        val_texture_split=1,  # photo 0 trains, photo 1 validates
        val_scenes=1,
        mix={"synthetic": 0.5, "homography": 0.5},
        homography={"size": [128, 96], "views": 3, "min_matches": 3, "train_photos": 1},
    )
    conf["train"].update(val_every=2, val_groups={"synthetic": 2, "homography": 1})
    conf["optim"]["steps"] = 4
    path.write_text(yaml.safe_dump(conf))
    with caplog.at_level(logging.INFO, logger="groupmatch"):
        train(path, progress=False)
    # validations at steps 0, 2 and 4: one in the last fifth, too few for a trend
    assert "fewer than 3 validations in the last fifth of the steps" in caplog.text
    records = [json.loads(line) for line in (tmp_path / "h" / "log.jsonl").open()]
    val = [r for r in records if "val" in r]
    assert [r["step"] for r in val] == [0, 2, 4]  # the untrained model first
    for r in val:
        assert {"synthetic", "homography"} <= set(r["val"])
        assert 0 <= r["val"]["homography"]["auc@5"] <= 100 and r["val"]["homography"]["pairs"] > 0
        assert r["val"]["score"] == pytest.approx(
            (r["val"]["synthetic"]["auc@5"] + r["val"]["homography"]["auc@5"]) / 2
        )
    # adaptive LightGlue on the same validation groups, once, beside step 0
    assert [r["step"] for r in val if "lightglue" in r] == [0]
    reference = val[0]["lightglue"]
    for kind in ("synthetic", "homography"):
        assert reference[kind]["pairs"] == val[0]["val"][kind]["pairs"]
        assert 0 <= reference[kind]["auc@5"] <= 100
    assert (tmp_path / "h" / BEST).is_file()
    # every validated file is kept, the best among them as it is
    steps = [r["step"] for r in val[1:]]
    kept = {
        s: torch.load(tmp_path / "h" / STEP_EXPORT.format(step=s), weights_only=True) for s in steps
    }
    best_step = max(
        steps, key=lambda s: (next(r for r in val if r["step"] == s)["val"]["score"], -s)
    )
    best_file = torch.load(tmp_path / "h" / BEST, weights_only=True)
    assert all(torch.equal(best_file[k], kept[best_step][k]) for k in best_file)
    assert cv2.imread(str(tmp_path / "h" / CURVES)).shape[0] > 100
    # both kinds of scene were built; the validation photo is not among the training ones
    from groupmatch.training.batching import load_scene

    train_photo = load_scene(tmp_path / "data" / "homography_train" / "0000" / "groups.pt")
    val_photo = load_scene(tmp_path / "data" / "homography_val" / "0000" / "groups.pt")
    assert train_photo["photo"] != val_photo["photo"]
    # val_groups per kind: the homography validation took its one (first) group's pairs
    assert len(val_photo["groups"]) > 1
    first_group_pairs = len(val_photo["groups"][0]["sources"])
    assert {r["val"]["homography"]["pairs"] for r in val} == {first_group_pairs}


def test_3d_groups_take_tracks_built_as_inference_builds_them(tmp_path):
    from groupmatch.errors import GroupmatchError
    from groupmatch.synthetic.geometry import project_keypoints_from_gt
    from groupmatch.training.batching import load_scene
    from groupmatch.training.synthetic import build_scene

    conf = load_config(_tiny_config(tmp_path, "t"))["data"]
    conf.update(size=[256, 192], tracks="lightglue", overlap_kind="covisibility")
    conf["features"]["max_keypoints"] = 256
    spec = {"name": "s", "seed": 4, "preset": "easy"}
    scene = load_scene(build_scene(tmp_path / "s", spec, conf, None))
    gt = load_ground_truth(tmp_path / "s")
    links = correct = 0
    for g in scene["groups"]:
        ids = [t.numpy() for t in g["track_ids"]]
        a, b = g["sources"][:2]
        kp_a, kp_b = (scene["features"][k]["keypoints"].numpy() for k in (a, b))
        for track in np.intersect1d(ids[0][ids[0] >= 0], ids[1][ids[1] >= 0]):
            u, v = np.flatnonzero(ids[0] == track)[0], np.flatnonzero(ids[1] == track)[0]
            proj, vis = project_keypoints_from_gt(
                gt, scene["names"][a], scene["names"][b], kp_a[[u]]
            )
            links += 1
            correct += bool(vis[0]) and np.linalg.norm(proj[0] - kp_b[v]) < 3.0
    assert links > 20
    assert correct / links > 0.8  # LightGlue tracks: mostly right
    # and not the true matches' tracks that the default builds
    exact = load_scene(build_scene(tmp_path / "e", spec, {**conf, "tracks": "true_matches"}, None))
    assert [g["sources"] for g in exact["groups"]] == [g["sources"] for g in scene["groups"]]
    assert any(
        not torch.equal(x, y)
        for ge, gl in zip(exact["groups"], scene["groups"], strict=True)
        for x, y in zip(ge["track_ids"], gl["track_ids"], strict=True)
    )
    with pytest.raises(GroupmatchError, match="data.tracks must be"):
        build_scene(tmp_path / "x", spec, {**conf, "tracks": "exact"}, None)


def test_training_configs_load_and_name_no_absolute_path():
    """Every shipped training config parses with the training defaults, and none of its paths
    is absolute (they are relative to the project root, where the command runs)."""
    root = Path(__file__).resolve().parents[1] / "configs"
    paths = sorted(root.glob("train*.yaml"))
    assert len(paths) >= 3

    def strings(value):
        if isinstance(value, dict):
            return [s for v in value.values() for s in strings(v)]
        if isinstance(value, list):
            return [s for v in value for s in strings(v)]
        return [value] if isinstance(value, str) else []

    for path in paths:
        conf = load_config(path)
        assert conf["train"]["out_dir"] and conf["data"]["root"], path.name
        absolute = [s for s in strings(conf) if s.startswith(("/", "~")) or s[1:3] == ":\\"]
        assert not absolute, f"{path.name}: {absolute}"
    late = load_config(root / "train_comatcher_v2_late.yaml")
    assert late["model"]["layers"] == [6, 7, 8]
    assert late["data"] == load_config(root / "train_comatcher_v2.yaml")["data"]  # shared data


def test_a_config_mix_replaces_the_default_mix(tmp_path):
    from groupmatch.training.config import load_config

    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"data": {"mix": {"real": 1.0}, "size": [64, 48]}}))
    data = load_config(path)["data"]
    assert data["mix"] == {"real": 1.0} and data["size"] == [64, 48]
    assert data["overlap_kind"] == "pixel"  # the rest of data still merges with the defaults


def test_a_misspelt_training_setting_is_named(tmp_path):
    from click.testing import CliRunner

    from groupmatch.errors import GroupmatchError
    from groupmatch_cli.main import main

    path = tmp_path / "c.yaml"
    for given, message in [
        ({"data": {"real": {"lookalike_negative": True}}},
         "unknown setting data.real.lookalike_negative (did you mean lookalike_negatives?)"),
        ({"optim": {"lrr": 1e-4}}, "unknown setting optim.lrr (did you mean lr?)"),
        ({"data": {"homography": {"seeds": 1}}},
         "unknown setting data.homography.seeds (did you mean seed?)"),
    ]:  # fmt: skip
        path.write_text(yaml.safe_dump(given))
        with pytest.raises(GroupmatchError) as err:
            load_config(path)
        assert str(err.value) == f"{path}: {message}"
    # the model's own keys (passed to CoMatcher) are settings too
    path.write_text(yaml.safe_dump({"model": {"theta": "lightglue", "flash": False}}))
    assert load_config(path)["model"]["theta"] == "lightglue"
    path.write_text(yaml.safe_dump({"train": {"out_dirr": "x"}}))
    result = CliRunner().invoke(main, ["train", "--config", str(path)])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1] == (
        f"error: {path}: unknown setting train.out_dirr (did you mean out_dir?)"
    )


def test_a_malformed_training_config_is_one_line_naming_the_setting(tmp_path):
    """Each was a traceback (a section that is not a mapping, YAML that does not parse) or
    misread (a list taken for section names, lr: 1e-4 read as text and failing hours later)."""
    from click.testing import CliRunner

    from groupmatch_cli.main import main

    path = tmp_path / "c.yaml"
    mapping = "must be a mapping of its settings"
    for text, message in [
        ("- data\n- optim\n", "must be a mapping of sections, got a list"),
        ("optim: 5\n", f"optim {mapping} (optim: {{key: value, ...}}), got 5"),
        ("data: {real: [a]}\n", f"data.real {mapping} (real: {{key: value, ...}}), got ['a']"),
        (": : :\n", "is not valid YAML (line 1, column 1): expected <block end>, but found ':'"),
        ("optim: {lr: 1e-4}\n", "optim.lr must be int or float, got '1e-4' "
                                "(YAML reads 1e-4 as text: write it with a point, e.g. 1.0e-4)"),
        ("optim: {steps: 30.5}\n", "optim.steps must be int, got 30.5"),
        ("model: {correlation: 1}\n", "model.correlation must be bool, got 1"),
        ("data: {presets: occluded}\n", "data.presets must be list, got 'occluded'"),
        ("data: {real: {lookalikes: many}}\n", "data.real.lookalikes must be int, got 'many'"),
        ("train: {val_groups: all}\n", "train.val_groups must be int or dict, got 'all'"),
        ("train: {checkpoint_every: 0}\n", "train.checkpoint_every must be at least 1, got 0"),
        ("optim: {lr: -0.1}\n", "optim.lr must be at least 0, got -0.1"),
    ]:  # fmt: skip
        path.write_text(text)
        whole_file = message.startswith(("must be a mapping of sections", "is not valid YAML"))
        message = f"training config {path} {message}" if whole_file else f"{path}: {message}"
        with pytest.raises(GroupmatchError) as err:
            load_config(path)
        assert str(err.value) == message
    result = CliRunner().invoke(main, ["train", "--config", str(path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1] == f"error: {message}"
    # None keeps meaning off or all, and the other types a setting takes pass
    path.write_text(
        "data: {textures: null, max_keypoints: null}\ntrain: {val_groups: {real: null}}\n"
    )
    assert load_config(path)["train"]["val_groups"] == {"real": None}


def test_a_second_training_on_the_same_run_or_caches_is_refused(tmp_path):
    """A session that starts the same training while the last one's still runs: refused before
    it writes, as two runs would write one checkpoint and one cache through the same names."""
    from click.testing import CliRunner

    from groupmatch.io import LOCK, output_lock
    from groupmatch_cli.main import main

    path = _tiny_config(tmp_path, "run")
    run, data = tmp_path / "run", tmp_path / "data"
    for held, hint in [
        (run, "wait for it to end, or set another train.out_dir"),
        (data, "wait for it to end (it builds the label caches this run reads)"),
    ]:
        with output_lock(held):
            result = CliRunner().invoke(main, ["train", "--config", path, "--quiet"])
        assert result.exit_code == 2, result.output
        assert result.output.strip().splitlines() == [
            f"error: {held} is in use by another groupmatch run (pid {os.getpid()}): {hint}"
        ]
        assert not (run / CHECKPOINT).exists()
        assert sorted(p.name for p in data.glob("*")) in ([], [LOCK])  # no cache begun
    # a run whose out_dir is its cache folder locks the folder once
    conf = yaml.safe_load(Path(path).read_text())
    conf["train"]["out_dir"] = conf["data"]["root"]
    conf["optim"]["steps"] = 1
    Path(path).write_text(yaml.safe_dump(conf))
    train(path, progress=False)
    assert torch.load(data / CHECKPOINT, weights_only=True)["step"] == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_training_on_cuda_without_cuda_is_refused_before_the_caches(tmp_path):
    from click.testing import CliRunner

    from groupmatch_cli.main import main

    path = _tiny_config(tmp_path, "run")
    result = CliRunner().invoke(main, ["train", "--config", path, "--device", "cuda"])
    assert result.exit_code == 2, result.output
    assert result.output.strip().splitlines()[-1] == (
        "error: CUDA is not available for --device cuda: use --device cpu"
    )
    assert not (tmp_path / "data").exists()  # no cache begun


def test_the_file_to_evaluate_is_picked_by_the_rule_set_before_the_run():
    from groupmatch.training.curves import pick_step

    def val(step, auc, lookalike, score=None):
        real = {"auc@5": auc, "lookalike_matches_per_pair": lookalike}
        return {"step": step, "val": {"real": real, "score": auc if score is None else score}}

    start = {**val(0, 43.2, 50.1), "lightglue": {"real": {"auc@5": 37.9,
             "lookalike_matches_per_pair": 38.4}}}  # fmt: skip
    log = [start, val(200, 44.0, 45.0), val(400, 41.6, 32.4), val(600, 42.5, 38.4),
           val(800, 42.5, 30.0)]  # fmt: skip
    # 400, 600 and 800 are at most LightGlue's 38.4; 600 and 800 tie on AUC: the earlier
    assert pick_step(log) == (600, "the best real AUC@5 (42.50) of 3 steps with "
                              "look-alike matches at most LightGlue's 38.4")  # fmt: skip
    # none down there: the best score, as the best file; the untrained step never counts
    assert pick_step(log[:2]) == (200, "the best score (no step at most LightGlue's 38.4 matches)")
    plain = [{"step": s, "val": {"score": v}} for s, v in [(0, 99.0), (200, 40.0), (400, 41.0)]]
    assert pick_step(plain) == (400, "the best score (no look-alike pairs in the log)")
    with pytest.raises(ValueError, match="no validation after step 0"):
        pick_step(plain[:1])


def test_train_status_reads_where_a_run_stands(tmp_path):
    """`groupmatch train --status`: the pace of the last process (a resumed run's seconds start
    again; a validation's long interval does not set the pace), every validation against
    LightGlue's line, the best and the picked step; no log is a one-line error."""
    from click.testing import CliRunner

    from groupmatch.training.curves import progress_lines, seconds_per_step
    from groupmatch_cli.main import main

    def rec(step, seconds):
        return {"step": step, "total": 1.5, "nll": 0.5, "conf": 0.25, "distill": 1.5,
                "seconds": seconds}  # fmt: skip

    def val(step, auc, matches):
        real = {"auc@5": auc, "matches_per_pair": matches}
        return {"step": step, "val": {"real": real, "homography": {"auc@5": 50.0},
                                      "score": auc}}  # fmt: skip

    # first process: 3 s a step; resumed at step 20: 2 s, and 30 s more for a validation
    train = [rec(10, 30), rec(20, 60), rec(30, 20), rec(40, 40), rec(50, 90), rec(60, 110)]
    assert seconds_per_step(train) == 2.0  # median of 2, 5, 2: the resumed process's
    assert seconds_per_step(train[:2]) == 3.0
    assert seconds_per_step(train[:3]) is None  # one record of the resumed process
    start = {**val(0, 47.0, 160.0), "lightglue": {"real": {"auc@5": 41.0,
             "matches_per_pair": 150.0}, "score": 41.0}}  # fmt: skip
    lines = progress_lines(train, [start, val(40, 48.5, 158.25)], 100)
    assert lines == [
        "step 60 of 100; 2.0 s a step lately, about 0.0 h to go (validations not counted)",
        "loss at step 60: 1.500 (nll 0.500, conf 0.250, distill 1.500)",
        "| step | score | homography AUC@5 | homography matches a pair | real AUC@5 "
        "| real matches a pair |",
        "|---|---|---|---|---|---|",
        "| LightGlue | 41.00 |  |  | 41.00 | 150.00 |",
        "| 0 | 47.00 | 50.00 |  | 47.00 | 160.00 |",
        "| 40 | 48.50 | 50.00 |  | 48.50 | 158.25 |",
        "best score: step 40 (48.50)",
        "to evaluate: step 40, the best score (no look-alike pairs in the log)",
    ]
    # the last fifth of 100 steps has no 3 validations yet: the trend says so at step 80+
    late = progress_lines([rec(90, 10)], [start, val(80, 48.0, 150.0)], 100)
    assert late[-1] == "validation: fewer than 3 validations in the last fifth of the steps"
    assert progress_lines([], [], 100) == ["step 0 of 100", "no validation yet"]

    path = _tiny_config(tmp_path, "run")
    result = CliRunner().invoke(main, ["train", "--config", str(path), "--status"])
    log = tmp_path / "run" / "log.jsonl"
    assert result.exit_code == 2
    assert result.output.strip() == (
        f"error: {log} does not exist: the run of {path} has not started "
        f"(groupmatch train --config {path} starts it)"
    )
    log.parent.mkdir()
    log.write_text("".join(json.dumps(r) + "\n" for r in [start, *train[:2]]))
    result = CliRunner().invoke(main, ["train", "--config", str(path), "--status"])
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[:2] == [f"{log}:", "step 20 of 3"]
    assert "| 0 | 47.00 | 50.00 |  | 47.00 | 160.00 |" in result.output
    assert not (tmp_path / "run" / "checkpoint.pt").exists()  # read, nothing trained
    args = ["train", "--config", str(path), "--status", "--restart", "--steps", "5"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2
    assert result.output.strip() == (
        "error: --status only reads the run's log: drop --restart and --steps "
        "(or drop --status to train)"
    )
    assert log.read_text().count("\n") == 3  # the log untouched
    # --status answers without torch (a second or two to import): a new process, as the user's
    code = (
        "import sys; from groupmatch_cli.main import main; "
        f"main(['train', '--config', {str(path)!r}, '--status'], standalone_mode=False); "
        "print('torch' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[0] == f"{log}:"
    assert done.stdout.splitlines()[-1] == "False"


def test_lookalike_groups_meet_the_pipeline_where_it_goes_wrong():
    """Views 0-2 see one side, 3-4 the other; the pipeline matches 0-3, 1-3 and 0-4 across (a
    symmetric object). Each look-alike pair gives a group: the look-alike with the views
    co-visible with it that the pipeline also matches with the target; repeats are dropped."""
    cov = np.array(
        [
            [1.0, 0.5, 0.3, 0.0, 0.0],
            [0.5, 1.0, 0.4, 0.0, 0.01],
            [0.3, 0.4, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.6],
            [0.0, 0.01, 0.0, 0.6, 1.0],
        ]
    )
    matched = np.zeros((5, 5), bool)
    for i, j in [(0, 1), (0, 2), (1, 2), (3, 4), (0, 3), (1, 3), (0, 4)]:
        matched[i, j] = True  # one direction is enough
    groups = lookalike_groups(cov, matched, np.random.default_rng(0), (3, 3), (0.1, 0.7), 10)
    assert groups == [
        (0, [3, 4], [True, True]),
        (1, [3], [True]),
        (3, [0, 1], [True, True]),
        (4, [0], [True]),
    ]
    capped = lookalike_groups(cov, matched, np.random.default_rng(0), (2, 2), (0.1, 0.7), 1)
    assert len(capped) == 1 and capped[0] in groups
    within = np.triu(cov >= 0.1, 1)  # the pipeline matches only co-visible pairs
    assert lookalike_groups(cov, within, np.random.default_rng(0), (2, 3), (0.1, 0.7), 10) == []


def test_lookalike_negatives_label_a_lookalike_sources_ignored_points_unmatched():
    """Target 0 with sources 1 (co-visible) and 2 (a look-alike): with the setting on, source
    2's ignored points and the target's against it become unmatched; a match whose partner is
    cut by max_keypoints stays ignored, and source 1 keeps its labels."""
    from groupmatch.training.batching import group_batch

    rng = np.random.default_rng(0)

    def image(n, scores):
        return {
            "keypoints": torch.from_numpy(rng.uniform(0, 100, (n, 2)).astype(np.float32)),
            "descriptors": torch.from_numpy(rng.normal(size=(n, 8)).astype(np.float32)),
            "scores": torch.tensor(scores, dtype=torch.float32),
            "image_size": torch.tensor([100, 100]),
        }

    scene = {"features": [image(4, [4, 3, 2, 1]), image(3, [1, 1, 1]), image(5, [5, 4, 3, 2, 1])]}
    group = {
        "target": 0,
        "sources": [1, 2],
        "labels0": [torch.tensor([0, -2, -1]), torch.tensor([-2, 3, -1, -2, 1])],
        "labels1": [torch.tensor([0, -2, -2, -1]), torch.tensor([-2, 4, -2, 1])],
        "track_ids": [torch.tensor([-1, -1, -1]), torch.tensor([-1] * 5)],
        "lookalike": [False, True],
    }
    plain = group_batch(scene, group)
    dense = group_batch(scene, group, lookalike_negatives=True)
    assert plain["labels0"].tolist() == [[0, -2, -1, -2, -2], [-2, 3, -1, -2, 1]]
    assert dense["labels0"].tolist() == [[0, -2, -1, -2, -2], [-1, 3, -1, -1, 1]]  # pads stay
    assert dense["labels1"].tolist() == [[0, -2, -2, -1], [-1, 4, -1, 1]]
    # each image keeps its 3 best points: the match 2:1-0:3 and 0:1-2:4 lose a partner
    cut = group_batch(scene, group, max_keypoints=3, lookalike_negatives=True)
    assert cut["labels0"][1].tolist() == [-1, -2, -1]
    assert cut["labels1"][1].tolist() == [-1, -2, -1]
    # what the training loop passes: off unless data.real.lookalike_negatives
    from groupmatch.training.real import real_conf

    assert real_conf({})["lookalike_negatives"] is False
    assert real_conf({"real": {"lookalike_negatives": True}})["lookalike_negatives"] is True


def test_training_passes_lookalike_negatives_to_the_batches(tmp_path, monkeypatch):
    import groupmatch.training.train as train_module

    seen = []
    batch = train_module.group_batch

    def recording(scene, group, max_keypoints, negatives):
        seen.append(negatives)
        return batch(scene, group, max_keypoints, negatives)

    monkeypatch.setattr(train_module, "group_batch", recording)
    path = Path(_tiny_config(tmp_path, "n", steps=1))
    conf = yaml.safe_load(path.read_text())
    conf["data"]["real"] = {"lookalike_negatives": True}
    path.write_text(yaml.safe_dump(conf))
    train(path, progress=False)
    assert seen == [True]


def test_curves_draw_lookalike_matches_and_the_distillation_where_the_log_has_them(tmp_path):
    import json

    import cv2

    from groupmatch.training.curves import plot_log

    def val(step, lookalike=None):
        real = {"auc@5": 40.0 + step / 100, "precision": 80.0, "recall": 60.0}
        if lookalike is not None:
            real["lookalike_matches_per_pair"] = lookalike
        return {"step": step, "val": {"score": real["auc@5"], "real": real}}

    train_rows = [{"step": s, "nll": 1.0 / s, "conf": 0.1} for s in (1, 2, 3)]
    for name, extra in (("plain", None), ("lookalike", 30.0)):
        rows = train_rows + [val(0, extra), val(200, extra and extra / 2)]
        rows[3]["lightglue"] = {"real": val(0, extra)["val"]["real"]}
        log = tmp_path / f"{name}.jsonl"
        log.write_text("".join(json.dumps(r) + "\n" for r in rows))
        image = cv2.imread(str(plot_log(log, tmp_path / f"{name}.png")))
        rows_of_panels = 3 if extra else 2
        assert image.shape[:2] == (260 * rows_of_panels, 840)
        if extra:  # the fifth panel has curves (coloured pixels), the sixth is blank
            fifth, sixth = image[520:, :420], image[520:, 420:]
            assert (fifth.max(2) - fifth.min(2) > 60).sum() > 100
            assert (sixth == 255).all()
    # a run with the distillation draws its loss as a third curve of the first panel
    from groupmatch.viz import group_colors

    third = group_colors(3)[2].astype(int)
    for distill in (None, 0.5):
        rows = [{**r, "distill": distill} for r in train_rows] + [val(0), val(200)]
        log = tmp_path / "distill.jsonl"
        log.write_text("".join(json.dumps(r) + "\n" for r in rows))
        picture = cv2.imread(str(plot_log(log, tmp_path / "distill.png")))[..., ::-1]  # RGB
        loss_panel = picture[:260, :420]
        drawn = (np.abs(loss_panel.astype(int) - third).sum(2) < 30).sum()
        assert (drawn > 50) == (distill is not None), drawn
