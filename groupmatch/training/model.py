"""Thin adapter around :class:`groupmatch.models.comatcher.CoMatcher` for training.

The loss needs each layer's features (deep supervision through the layer's match head, labels
of the per-layer confidences). CoMatcher's forward returns only the last layer's assignment, so
:func:`forward_with_layers` reads layer ``k``'s output where layer ``k + 1`` takes it as input
(forward pre-hooks on that layer's self-attention, called on the sources first, then on the
target copies).
"""

from __future__ import annotations

import types

import torch
from torch import nn

from ..models.comatcher import CoMatcher, SourceCrossBlock
from ..models.lightglue import apply_rotary

MODEL_KEYS = ("multiview", "geometric", "correlation", "theta", "filter_threshold", "flash")


def _geometric_attention(self, q, k, v, encoding, pi, pj, mate, attn_mask, scale):
    """:meth:`SourceCrossBlock._geometric_attention` without in-place scatters, so that
    autograd can differentiate it (the model's version writes into a tensor it also reads)."""
    p, n = mate.shape
    has = mate >= 0
    count = has.sum(1)
    order = torch.sort((~has).to(torch.uint8), dim=1, stable=True).indices
    k1, k0 = int(count.max()), int((n - count).max())
    dh = q.shape[-1]

    def rows(t, idx):
        return t.gather(2, idx[:, None, :, None].expand(-1, t.shape[1], -1, t.shape[-1]))

    qi = q[pi]
    out = qi.new_zeros(qi.shape)
    if k0:
        plain_idx = order[:, n - k0 :]
        res = self.inner_attn(rows(qi, plain_idx), k[pj], v[pj], attn_mask, scale=scale)
        out = out.scatter(2, plain_idx[:, None, :, None].expand(-1, qi.shape[1], -1, dh), res)
    if k1:
        rot_idx = order[:, :k1]
        w = mate.gather(1, rot_idx).clamp(min=0)
        enc_j = encoding[:, pj, 0]
        enc_w = enc_j.gather(2, w[None, :, :, None].expand(2, -1, -1, dh))[:, :, None]
        q_rot = apply_rotary(enc_w, rows(qi, rot_idx))
        k_rot = apply_rotary(encoding, k)[pj]
        res = self.inner_attn(q_rot, k_rot, v[pj], attn_mask, scale=scale)
        real = (torch.arange(k1, device=q.device)[None] < count[:, None])[:, None, :, None]
        idx = rot_idx[:, None, :, None].expand(-1, qi.shape[1], -1, dh)
        out = out.scatter(2, idx, torch.where(real, res, out.gather(2, idx)))
    return out


def build_model(conf: dict) -> CoMatcher:
    """CoMatcher with the pretrained DISK-LightGlue trunk and fresh (zero-gated) modules."""
    model = CoMatcher({k: conf[k] for k in MODEL_KEYS if k in conf})
    for block in model.source_cross:
        if isinstance(block, SourceCrossBlock):
            block._geometric_attention = types.MethodType(_geometric_attention, block)
    return model


def set_trainable(model: CoMatcher, train_trunk: bool = False, train_confidence: bool = False):
    """Multi-view modules always train; the LightGlue trunk and its token-confidence heads only
    on request. Returns the names of the trainable parameters."""
    for name, p in model.named_parameters():
        if name.startswith(("source_cross.", "target_cross.")):
            p.requires_grad_(True)
        elif name.startswith("lightglue.token_confidence."):
            p.requires_grad_(train_trunk or train_confidence)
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
