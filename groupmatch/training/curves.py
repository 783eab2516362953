"""Training curves from ``log.jsonl``: loss terms, and each validation kind's AUC@5, precision
and recall, with adaptive LightGlue's on the same groups as a flat line where the log has it,
drawn into one PNG (``curves.png`` beside the log)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..viz import draw_curves, write_png


def read_log(path: Path | str) -> tuple[list[dict], list[dict]]:
    """The training records and the validation records of a log, in order."""
    train, val = [], []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            (val if "val" in rec else train).append(rec)
    return train, val


def plot_log(log_path: Path | str, png_path: Path | str) -> Path:
    """Write the curves of a training log as one PNG; returns its path."""
    train, val = read_log(log_path)
    steps = [r["step"] for r in train]
    panels = [
        draw_curves({k: (steps, [r[k] for r in train]) for k in ("nll", "conf")}, "training loss")
    ]
    kinds = sorted({k for r in val for k, v in r["val"].items() if isinstance(v, dict)})
    reference = next((r["lightglue"] for r in val if "lightglue" in r), {})
    for metric in ("auc@5", "precision", "recall"):
        series = {
            kind: (
                [r["step"] for r in val if kind in r["val"]],
                [r["val"][kind][metric] for r in val if kind in r["val"]],
            )
            for kind in kinds
        }
        for kind in kinds:
            if kind in reference and series[kind][0]:
                span = [min(series[kind][0]), max(series[kind][0])]
                series[f"{kind}, LightGlue"] = (span, [reference[kind][metric]] * 2)
        panels.append(draw_curves(series, f"validation {metric}"))
    top, bottom = np.concatenate(panels[:2], 1), np.concatenate(panels[2:], 1)
    return write_png(png_path, np.concatenate([top, bottom], 0))


__all__ = ["plot_log", "read_log"]
