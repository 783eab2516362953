"""Training loop of CoMatcher's multi-view modules: seeded, checkpointed, resumable.

``train(config_path)`` builds (or reuses) the training and validation groups of each source that
``data.mix`` names (3D synthetic scenes, homographies of photos, real photo sets; see
:mod:`.batching`), trains Source Cross, Target Cross and
CoMatcher's confidence heads with the LightGlue trunk frozen (``model.train_trunk`` unfreezes
it) on ``train.device``, validates periodically, and writes into ``train.out_dir``::

    checkpoint.pt     trainable parameters, optimizer, step, RNG states, best validation
                      (weights_only loadable)
    log.jsonl         one line per logged step: loss terms and learning rate; ``val`` lines
                      per validation kind (synthetic, homography, real) with AUC@5/10/20,
                      precision and recall, and ``score`` (their mean AUC@5); step 0 is the
                      untrained model
    curves.png        those curves (rewritten at every validation)
    comatcher_mv.pt   the multi-view modules in fp16 (``CoMatcher.multiview_state_dict``)
    comatcher_mv_best.pt  the same at the best validation score so far
    comatcher_mv_step00200.pt ...  the same at each validation (a few MB each)

A run stopped at any point resumes from its last checkpoint and ends with the same weights as an
uninterrupted run (on CPU).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import diff_configs
from ..errors import GroupmatchError
from ..io import output_lock
from ..models.comatcher import MULTIVIEW_PREFIXES, CoMatcher
from ..models.weights import select_device
from .batching import cache_dirs, group_batch, load_splits, pair_weights
from .config import default_config, load_config
from .curves import late_trend, plot_log, read_log, trend_message
from .losses import comatcher_loss, distillation_labels
from .metrics import evaluate_groups
from .model import (
    build_model,
    check_init,
    forward_with_layers,
    set_trainable,
    trainable_state_dict,
)
from .real import real_conf
from .records import save_atomic

CHECKPOINT = "checkpoint.pt"
EXPORT = "comatcher_mv.pt"
BEST = "comatcher_mv_best.pt"  # the multi-view modules at the best validation score so far
STEP_EXPORT = "comatcher_mv_step{step:05d}.pt"  # the same at each validation
CURVES = "curves.png"

logger = logging.getLogger("groupmatch")


def lr_factor(step: int, steps: int, warmup: int, min_factor: float) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to ``min_factor``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(steps - warmup, 1)
    return min_factor + (1 - min_factor) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def make_optimizer(model: torch.nn.Module, conf: dict) -> torch.optim.Optimizer:
    """Adam(W) over the trainable parameters; residual gates get ``gate_lr_scale`` times the
    rate (they start at 0 and the rest of a block only learns once its gate opens)."""
    gates, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (gates if name.endswith(".gate") else rest).append(p)
    groups = [
        {"params": rest, "lr": conf["lr"], "base_lr": conf["lr"]},
        {"params": gates, "lr": conf["lr"], "base_lr": conf["lr"] * conf["gate_lr_scale"]},
    ]
    return torch.optim.AdamW(groups, weight_decay=conf["weight_decay"])


def save_checkpoint(
    path: Path, model, optimizer, step: int, rng, conf: dict, best: dict | None = None
) -> None:
    """Atomically write the training state (tensors and plain containers only)."""
    state = {
        "step": step,
        "best": best or {},
        "model": trainable_state_dict(model),
        "optimizer": optimizer.state_dict(),
        "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()},
        "config": conf,
    }
    save_atomic(state, path)


def load_checkpoint(path: Path, model, optimizer, rng) -> tuple[int, dict]:
    """Restore a :func:`save_checkpoint` file; returns its step and best validation record."""
    state = torch.load(path, weights_only=True)
    own = trainable_state_dict(model)
    if set(state["model"]) != set(own):
        raise GroupmatchError(
            f"Checkpoint {path} holds other parameters than this configuration trains: "
            "pass --restart to start over, or set another train.out_dir"
        )
    model.load_state_dict(state["model"], strict=False)
    optimizer.load_state_dict(state["optimizer"])
    rng.bit_generator.state = state["rng"]["numpy"]
    torch.set_rng_state(state["rng"]["torch"])
    return int(state["step"]), dict(state.get("best") or {})


# settings a resumed run may change: where its files are and how fast it runs, not what it
# learns
RESUMABLE_CHANGES = (
    "train.out_dir",  # a run moved with its folder
    "data.root",
    "data.textures",
    "data.real.datasets",
    "data.real.cache",
    "train.device",
    "train.num_threads",
    "train.checkpoint_every",
    "train.log_every",
    "optim.batch_groups",  # a CPU run continued on a GPU (--batch-groups)
)


def check_resumable(path: Path, conf: dict) -> None:
    """Refuse to resume the checkpoint ``path`` under other training settings than it was
    trained with (the run would be neither's); settings that one of the two versions lacks
    are not compared."""
    stored = torch.load(path, weights_only=True).get("config") or {}

    def has(config: dict, key: str) -> bool:
        for part in key.split("."):
            if not isinstance(config, dict) or part not in config:
                return False
            config = config[part]
        return True

    changed = [
        k
        for k in diff_configs(stored, conf)
        if has(stored, k) and has(conf, k) and k not in RESUMABLE_CHANGES
    ]
    if changed:
        raise GroupmatchError(
            f"{path} was trained with other settings ({', '.join(changed)}): pass --restart to "
            "start over with these, or set another train.out_dir"
        )


def export_weights(model, path: Path) -> Path:
    """The multi-view modules in fp16 (loadable by ``CoMatcher(mv_weights=path)``), without
    the layers whose blocks have zero gates (``multiview_state_dict(compact=True)``); the
    recorded settings (layers, depth threshold) stay as they are."""
    state = {
        k: (
            v.detach().half()
            if v.is_floating_point() and k.startswith(MULTIVIEW_PREFIXES)
            else v.detach()
        ).clone()
        for k, v in model.multiview_state_dict(compact=True).items()
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_atomic(state, path)


def validate(
    model, scenes: list[dict], max_groups: int | None = None, max_keypoints: int | None = None
) -> dict[str, float]:
    """AUC@5/10/20 (of relative pose, or of the homography's corner error in pixels),
    precision and recall of ``model`` on validation groups of one kind."""
    was_training = model.training
    model.eval()
    try:
        return evaluate_groups(
            lambda d: model(d)["matches0"], scenes, max_groups, max_keypoints, spread=True
        )
    finally:
        model.train(was_training)


def validate_kinds(model, val: dict[str, list[dict]], conf: dict) -> dict[str, dict]:
    """:func:`validate` on each kind of validation scenes; ``score`` is the mean AUC@5 of the
    kinds ``train.score_kinds`` names (None: all), the one the best file is chosen on.
    ``train.val_groups`` is a number of groups for every kind, or one per kind (a kind it does
    not name, or names with None, is validated on all its groups)."""
    tconf = conf["train"]
    counts = tconf["val_groups"]
    if not isinstance(counts, dict):
        counts = dict.fromkeys(val, counts)
    out = {
        kind: validate(model, scenes, counts.get(kind), conf["data"]["max_keypoints"])
        for kind, scenes in val.items()
        if scenes
    }
    chosen = [m["auc@5"] for k, m in out.items() if k in (tconf.get("score_kinds") or out)]
    out["score"] = float(np.mean(chosen)) if chosen else 0.0
    return out


def _log(path: Path, record: dict) -> None:
    with path.open("a") as fd:
        fd.write(json.dumps(record) + "\n")


def train(
    config_path: Path | str,
    resume: bool = True,
    overrides: dict | None = None,
    stop_after: int | None = None,
    progress: bool = True,
) -> Path:
    """Train the multi-view modules as configured; returns the exported weights' path.

    resume: continue from ``out_dir/checkpoint.pt`` if there is one (else start over, removing
    the old log). stop_after: end this call after that many steps in total (the checkpoint is
    written), as an interruption would; a later call resumes.
    """
    conf = load_config(config_path, overrides)
    tconf = conf["train"]
    threads = torch.get_num_threads()
    # a second run on the same out_dir (a session's restart while the last session's run goes
    # on) would write the same checkpoint through the same temporary names: refused at once
    with output_lock(tconf["out_dir"], "wait for it to end, or set another train.out_dir"):
        if tconf["num_threads"]:
            torch.set_num_threads(int(tconf["num_threads"]))
        try:
            return _train(conf, resume, stop_after, progress)
        finally:
            torch.set_num_threads(threads)


@contextlib.contextmanager
def cache_locks(conf: dict) -> Iterator[None]:
    """Hold the lock of each label cache folder while the caches are built (or found built):
    two runs sharing caches may train side by side, but only one builds them."""
    held = {Path(conf["train"]["out_dir"]).resolve()}  # the run's own lock is not reentrant
    with contextlib.ExitStack() as stack:
        for folder in cache_dirs(conf["data"]):
            if folder.resolve() not in held:
                held.add(folder.resolve())
                hint = "wait for it to end (it builds the label caches this run reads)"
                stack.enter_context(output_lock(folder, hint))
        yield


LOSS_TERMS = ("total", "nll", "conf", "distill")  # logged every log_every steps


def pairwise_lightglue(mconf: dict, device) -> CoMatcher:
    """Pairwise LightGlue as a CoMatcher: zero gates and no correlation are LightGlue exactly."""
    return build_model({**mconf, "init": None, "correlation": False}).to(device)


def lightglue_teacher(mconf: dict, device) -> CoMatcher:
    """Pairwise LightGlue as training runs CoMatcher (every layer), frozen: the teacher of
    ``optim.distill_weight``."""
    return pairwise_lightglue(mconf, device).train().requires_grad_(False)


def _train(conf: dict, resume: bool, stop_after: int | None, progress: bool) -> Path:
    tconf, oconf, mconf = conf["train"], conf["optim"], conf["model"]
    out_dir = Path(tconf["out_dir"])
    ckpt_path, log_path = out_dir / CHECKPOINT, out_dir / tconf["log"]
    check_init(mconf)
    device = select_device(tconf.get("device") or "cpu")  # before hours of caches, not after
    if resume and ckpt_path.is_file():
        check_resumable(ckpt_path, conf)

    with cache_locks(conf):
        train_scenes = load_splits(conf["data"], "train", progress)
        val_scenes = load_splits(conf["data"], "val", progress) if tconf["val_every"] else {}
    items = {k: [(s, g) for s in scenes for g in s["groups"]] for k, scenes in train_scenes.items()}
    items = {k: v for k, v in items.items() if v}
    if not items:
        raise GroupmatchError("No training groups: check data.overlap and data.num_sources.")
    kinds = sorted(items)
    share = np.array([float(conf["data"]["mix"].get(k, 0)) for k in kinds])
    share = share / share.sum()
    negatives = bool(real_conf(conf["data"])["lookalike_negatives"])

    torch.manual_seed(tconf["seed"])
    rng = np.random.default_rng(tconf["seed"])
    model = build_model(mconf)
    set_trainable(model, mconf["train_trunk"], mconf["train_confidence"], mconf.get("layers"))
    model.to(device).train()
    optimizer = make_optimizer(model, oconf)

    step, best = 0, {}
    if resume and ckpt_path.is_file():
        step, best = load_checkpoint(ckpt_path, model, optimizer, rng)
    elif log_path.exists():
        log_path.unlink()
    steps = int(oconf["steps"])
    end = steps if stop_after is None else min(steps, int(stop_after))
    params = [p for p in model.parameters() if p.requires_grad]
    distill_weight = float(oconf["distill_weight"])
    distill_kinds = set(oconf["distill_kinds"] or ())  # config.check_distill_kinds
    teacher = lightglue_teacher(mconf, device) if distill_weight else None
    if val_scenes and step == 0 and end > 0:
        # where the curves start, and adaptive LightGlue on the same groups: the line a
        # trained file has to pass
        lightglue = pairwise_lightglue(mconf, device)
        record = {"step": 0, "val": validate_kinds(model, val_scenes, conf), "seconds": 0}
        record["lightglue"] = validate_kinds(lightglue, val_scenes, conf)
        _log(log_path, record)
        del lightglue
    bar = tqdm(total=steps, initial=step, desc="train", unit="step", disable=not progress)
    window: list[dict] = []
    t0 = time.time()
    while step < end:
        factor = lr_factor(step, steps, oconf["warmup"], oconf["min_lr_factor"])
        for g in optimizer.param_groups:
            g["lr"] = g["base_lr"] * factor
        optimizer.zero_grad(set_to_none=True)
        terms = []
        batch = int(oconf.get("batch_groups", 1))
        for _ in range(batch):  # gradients of the step's groups accumulate
            kind = kinds[int(rng.choice(len(kinds), p=share))] if len(kinds) > 1 else kinds[0]
            scene, group = items[kind][int(rng.integers(len(items[kind])))]
            data = group_batch(scene, group, conf["data"]["max_keypoints"], negatives)
            data = {k: v.to(device) for k, v in data.items()}
            weights = pair_weights(group, oconf["lookalike_weight"]).to(device)
            pred, layer_scores = forward_with_layers(model, data)
            distill = None
            if teacher is not None and kind in distill_kinds:
                with torch.no_grad():
                    taught = teacher(data)
                distill = distillation_labels(
                    data["labels0"], data["labels1"], taught["matches0"], taught["matches1"],
                    data.get("mask_s"),
                )  # fmt: skip
            losses = comatcher_loss(
                pred,
                layer_scores,
                data,
                oconf["alpha"],
                oconf["deep_supervision"],
                model.conf["filter_threshold"],
                weights,
                distill,
                distill_weight,
            )
            (losses["total"] / batch).backward()
            terms.append({k: float(losses[k].detach()) for k in LOSS_TERMS})
        if oconf["grad_clip"]:
            torch.nn.utils.clip_grad_norm_(params, oconf["grad_clip"])
        optimizer.step()
        step += 1
        window.append({k: float(np.mean([t[k] for t in terms])) for k in terms[0]})
        bar.update()
        bar.set_postfix(loss=f"{window[-1]['total']:.3f}")
        if step % tconf["log_every"] == 0 or step == end:
            rec = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            trained = [b for b in model.source_cross if b.gate.requires_grad]
            gate = float(np.mean([b.gate.abs().mean().item() for b in trained] or [0.0]))
            _log(
                log_path,
                {
                    "step": step,
                    **rec,
                    "lr": oconf["lr"] * factor,
                    "gate": gate,
                    "seconds": time.time() - t0,
                },
            )
            window = []
        if val_scenes and (step % tconf["val_every"] == 0 or step == steps):
            metrics = validate_kinds(model, val_scenes, conf)
            _log(log_path, {"step": step, "val": metrics, "seconds": time.time() - t0})
            # each validated file is kept: a later choice on the tuning split may weigh more
            # than the score (the look-alike matches, SfM), and a checkpoint holds only the last
            export_weights(model, out_dir / STEP_EXPORT.format(step=step))
            if metrics["score"] > best.get("score", -1.0):
                best = {"step": step, "score": metrics["score"]}
                export_weights(model, out_dir / BEST)
            plot_log(log_path, out_dir / CURVES)
        if step % tconf["checkpoint_every"] == 0 or step == end:
            save_checkpoint(ckpt_path, model, optimizer, step, rng, conf, best)
    bar.close()
    if val_scenes and step == steps:
        logger.info(trend_message(late_trend(read_log(log_path)[1], steps)))
    return export_weights(model, out_dir / EXPORT)


__all__ = [
    "default_config",
    "export_weights",
    "load_config",
    "lr_factor",
    "train",
    "validate",
]
