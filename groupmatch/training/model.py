"""Thin adapter around :class:`groupmatch.models.comatcher.CoMatcher` for training.

The loss needs each layer's features (deep supervision through the layer's match head, labels
of the per-layer confidences). CoMatcher's forward returns only the last layer's assignment, so
:func:`forward_with_layers` reads layer ``k``'s output where layer ``k + 1`` takes it as input
(forward pre-hooks on that layer's self-attention, called on the sources first, then on the
target copies).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..errors import GroupmatchError
from ..models.comatcher import CoMatcher
from .config import MODEL_KEYS


def check_init(conf: dict) -> None:
    """The file ``conf["init"]`` names exists (checked before the data is built, which can take
    long)."""
    if conf.get("init") and not Path(conf["init"]).is_file():
        raise GroupmatchError(
            f"model.init: {conf['init']} does not exist: put the file to start from there "
            "(the config's header says how), or set model.init: null for zero gates"
        )


def build_model(conf: dict) -> CoMatcher:
    """CoMatcher with the pretrained DISK-LightGlue trunk and fresh (zero-gated) modules, or
    the multi-view modules of the file ``conf["init"]`` (a ``multiview_state_dict``, such as
    the shipped one; its recorded layers and depth threshold apply)."""
    model_conf = {k: conf[k] for k in MODEL_KEYS if k in conf}
    if conf.get("init"):
        check_init(conf)
        model_conf["mv_weights"] = conf["init"]
    return CoMatcher(model_conf)


def set_trainable(
    model: CoMatcher,
    train_trunk: bool = False,
    train_confidence: bool = True,
    layers: list[int] | None = None,
):
    """Multi-view modules train (those of ``layers`` only, if given: the others keep their zero
    gates, so inference skips them), CoMatcher's own confidence heads with ``train_confidence``
    (by the confidence BCE alone: their input is detached), the LightGlue trunk only with
    ``train_trunk``. Returns the names of the trainable parameters."""
    n = len(model.source_cross)
    chosen = set(range(n)) if layers is None else {int(k) % n for k in layers}
    for name, p in model.named_parameters():
        if name.startswith(("source_cross.", "target_cross.")):
            p.requires_grad_(int(name.split(".")[1]) in chosen)
        elif name.startswith("token_confidence."):
            p.requires_grad_(train_confidence)
        else:
            p.requires_grad_(train_trunk)
    return [n for n, p in model.named_parameters() if p.requires_grad]


def trainable_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The parameters that train (what checkpoints hold)."""
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    return {k: v.detach().clone() for k, v in model.state_dict().items() if k in names}


def forward_with_layers(
    model: CoMatcher, data: dict[str, torch.Tensor]
) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
    """CoMatcher's prediction and the log assignments (M, N+1, T+1) of layers 0..L-2, each from
    that layer's output through that layer's match head."""
    lg = model.lightglue
    captured: dict[int, list[torch.Tensor]] = {}
    handles = []
    for k in range(1, len(lg.transformers)):

        def hook(_module, args, k=k):
            captured.setdefault(k - 1, []).append(args[0])

        handles.append(lg.transformers[k].self_attn.register_forward_pre_hook(hook))
    try:
        pred = model(data)
    finally:
        for h in handles:
            h.remove()
    mask = data.get("mask_s")
    mask = None if mask is None or bool(mask.all()) else mask.bool()
    scores = []
    for k in sorted(captured):
        x_s, x_t = captured[k][:2]
        scores.append(lg.log_assignment[k].scores(x_s, x_t, mask, None))
    return pred, scores
