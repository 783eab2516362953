"""CoMatcher's training loss: LightGlue's assignment NLL per source-target pair plus the binary
cross-entropy of the per-layer confidences, averaged over the M pairs of a group; optionally
a distillation term on the keypoints the labels ignore.

Labels per pair: ``labels0`` (M, N) long, the target keypoint matched to each source keypoint,
-1 unmatched, -2 ignored (and padding); ``labels1`` (M, T) likewise for target keypoints.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..models.lightglue import filter_matches


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask`` along the last dim, 0 where nothing is selected."""
    total = torch.where(mask, values, values.new_zeros(())).sum(-1)
    return total / mask.sum(-1).clamp(min=1)


def assignment_nll(
    log_assignment: torch.Tensor, labels0: torch.Tensor, labels1: torch.Tensor
) -> torch.Tensor:
    """Per-pair loss (M,) of a log assignment (M, N+1, T+1).

    ``mean_pos(-log P[u, x]) + 0.5 * (mean_unmatched0(-log P[u, T]) + mean_unmatched1(-log
    P[N, x]))``; a term without labels counts 0.
    """
    n, t = log_assignment.shape[1] - 1, log_assignment.shape[2] - 1
    pos = labels0 >= 0
    logp_pos = log_assignment[:, :n, :t].gather(2, labels0.clamp(min=0)[..., None]).squeeze(-1)
    nll_pos = _masked_mean(-logp_pos, pos)
    nll_neg0 = _masked_mean(-log_assignment[:, :n, t], labels0 == -1)
    nll_neg1 = _masked_mean(-log_assignment[:, n, :t], labels1 == -1)
    return nll_pos + 0.5 * (nll_neg0 + nll_neg1)


def confidence_targets(
    layer_scores: list[torch.Tensor], final_matches0: torch.Tensor, filter_threshold: float
) -> torch.Tensor:
    """(L', M, N) float: does each layer's dual-softmax mutual-nearest-neighbour estimate (with
    the match threshold) agree with the final one? ``layer_scores``: L' log assignments."""
    out = []
    for scores in layer_scores:
        m0 = filter_matches(scores.detach(), filter_threshold)[0]
        out.append((m0 == final_matches0).float())
    return torch.stack(out)


def confidence_bce(
    confidences: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-pair mean BCE (M,) over layers and valid source points; confidences, targets
    (L', M, N), mask (M, N) bool or None."""
    bce = F.binary_cross_entropy(confidences.clamp(1e-6, 1 - 1e-6), targets, reduction="none")
    if mask is None:
        return bce.mean((0, 2))
    per_layer = _masked_mean(bce, mask[None].expand_as(bce))  # (L', M)
    return per_layer.mean(0)


def distillation_labels(
    labels0: torch.Tensor,
    labels1: torch.Tensor,
    teacher0: torch.Tensor,
    teacher1: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels (M, N), (M, T) for the keypoints ``labels0``/``labels1`` ignore (-2) only, from a
    teacher's matches ``teacher0`` (M, N) / ``teacher1`` (M, T) (index or -1): its match where
    both keypoints are ignored, -1 where it leaves one unmatched, -2 elsewhere (every labelled
    keypoint, a teacher's match to a labelled one, and source padding, False in ``mask``).

    Why: sparse reference labels reach few of a real pair's keypoints; on the rest the loss
    says nothing, and version 3's passes came to match fewer of them than LightGlue does."""
    ignored0 = labels0 == -2
    if mask is not None:
        ignored0 = ignored0 & mask.bool()
    ignored1 = labels1 == -2
    out0, out1 = torch.full_like(labels0, -2), torch.full_like(labels1, -2)
    pos0 = ignored0 & (teacher0 >= 0) & ignored1.gather(1, teacher0.clamp(min=0))
    pos1 = ignored1 & (teacher1 >= 0) & ignored0.gather(1, teacher1.clamp(min=0))
    out0[pos0], out1[pos1] = teacher0[pos0], teacher1[pos1]
    out0[ignored0 & (teacher0 == -1)] = -1
    out1[ignored1 & (teacher1 == -1)] = -1
    return out0, out1


def comatcher_loss(
    pred: dict[str, torch.Tensor],
    layer_scores: list[torch.Tensor],
    data: dict[str, torch.Tensor],
    alpha: float = 1.0,
    deep_supervision: bool = True,
    filter_threshold: float = 0.1,
    pair_weights: torch.Tensor | None = None,
    distill: tuple[torch.Tensor, torch.Tensor] | None = None,
    distill_weight: float = 0.0,
) -> dict[str, torch.Tensor]:
    """The loss of one group.

    pred: CoMatcher output (``log_assignment`` (M, N+1, T+1), ``matches0`` (M, N),
    ``confidences`` (L-1, M, N)); layer_scores: log assignments of layers 0..L-2 through each
    layer's match head (confidences[k] belongs to layer k's output); pair_weights (M,) the
    weight of each pair in the group's mean (None: equal); distill: labels of the ignored
    keypoints (:func:`distillation_labels`) whose last-layer NLL adds ``distill_weight`` times.
    Returns ``total`` (scalar), ``nll`` (scalar, last layer), ``nll_layers`` (L,), ``conf`` and
    ``distill`` (scalars) for logging.
    """
    labels0, labels1 = data["labels0"], data["labels1"]
    final = assignment_nll(pred["log_assignment"], labels0, labels1)  # (M,)
    if pair_weights is None:
        pair_weights = final.new_ones(final.shape)
    elif pair_weights.shape != final.shape:
        raise ValueError(
            f"pair_weights: expected shape {tuple(final.shape)}, got {tuple(pair_weights.shape)}"
        )
    weights = pair_weights.to(final) / pair_weights.sum().clamp(min=1e-12)
    per_layer = [assignment_nll(s, labels0, labels1) for s in layer_scores] + [final]
    nll_layers = torch.stack([(x * weights).sum() for x in per_layer])
    nll = nll_layers.mean() if deep_supervision else nll_layers[-1]
    conf = pred["log_assignment"].new_zeros(())
    if alpha and len(layer_scores) and pred["confidences"].numel():
        targets = confidence_targets(layer_scores, pred["matches0"], filter_threshold)
        conf = (confidence_bce(pred["confidences"], targets, data.get("mask_s")) * weights).sum()
    distilled = pred["log_assignment"].new_zeros(())
    if distill is not None and distill_weight:
        distilled = (assignment_nll(pred["log_assignment"], *distill) * weights).sum()
    return {
        "total": nll + alpha * conf + distill_weight * distilled,
        "nll": nll_layers[-1].detach(),
        "nll_layers": nll_layers.detach(),
        "conf": conf,  # keeps its graph: the heads train by it alone
        "distill": distilled.detach(),
    }
