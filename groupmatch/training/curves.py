"""Training curves from ``log.jsonl``: loss terms, and each validation kind's AUC@5, precision
and recall (and the matches predicted on look-alike pairs, where the log has them), with
adaptive LightGlue's on the same groups as a flat line where the log has it, drawn into one PNG
(``curves.png`` beside the log), two panels a row."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import GroupmatchError
from ..text import plural
from ..viz import draw_curves, write_picture
from .config import load_config


def read_log(path: Path | str) -> tuple[list[dict], list[dict]]:
    """The training records and the validation records of a log, in order."""
    train, val = [], []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            (val if "val" in rec else train).append(rec)
    return train, val


def late_trend(val: list[dict], steps: int, fraction: float = 0.2) -> dict | None:
    """How the validation score moves over the last ``fraction`` of ``steps``: a least-squares
    line through the validations there (``val`` as :func:`read_log` gives them).

    None with fewer than 3 of them; else ``from``/``to`` (their first and last step),
    ``validations``, ``slope_per_1000`` steps, ``change`` (the line's rise from ``from`` to
    ``to``), ``noise`` (the standard deviation of the scores about the line) and ``flat``: the
    line rises or falls by no more than that noise, so more steps would not be expected to move
    the score by more than one validation differs from the next."""
    start = steps * (1 - fraction)
    late = [(r["step"], r["val"]["score"]) for r in val if r["step"] >= start]
    if len(late) < 3:
        return None
    x, y = np.array(late, dtype=np.float64).T
    slope, intercept = np.polyfit(x, y, 1)
    residuals = y - (slope * x + intercept)
    noise = float(np.sqrt((residuals**2).sum() / (len(x) - 2)))
    change = float(slope * (x[-1] - x[0]))
    return {
        "from": int(x[0]),
        "to": int(x[-1]),
        "validations": len(x),
        "slope_per_1000": float(slope * 1000),
        "change": change,
        "noise": noise,
        "flat": abs(change) <= noise,
    }


def pick_step(val: list[dict], kind: str = "real") -> tuple[int, str]:
    """The validated step to evaluate further (``val`` as :func:`read_log` gives them, the
    untrained step 0 left out), and why: the best ``kind`` AUC@5 among the steps whose matches
    on look-alike pairs are at most adaptive LightGlue's on the same pairs (the step-0 record's
    ``lightglue``); where none is, or the log has no look-alike pairs, the best score (the
    run's best file). Ties go to the earlier step, as the best file does."""
    key = "lookalike_matches_per_pair"
    trained = [r for r in val if r["step"] > 0]
    if not trained:
        raise ValueError("the log holds no validation after step 0")
    best = max(trained, key=lambda r: (r["val"]["score"], -r["step"]))
    line = next((r["lightglue"].get(kind, {}) for r in val if "lightglue" in r), {}).get(key)
    if line is None:
        return best["step"], "the best score (no look-alike pairs in the log)"
    below = [r for r in trained if r["val"].get(kind, {}).get(key, np.inf) <= line]
    if not below:
        return best["step"], f"the best score (no step at most LightGlue's {line:.1f} matches)"
    pick = max(below, key=lambda r: (r["val"][kind]["auc@5"], -r["step"]))
    return pick["step"], (
        f"the best {kind} AUC@5 ({pick['val'][kind]['auc@5']:.2f}) of "
        f"{plural(len(below), 'step')} with look-alike matches at most LightGlue's {line:.1f}"
    )


def trend_message(trend: dict | None) -> str:
    """One line for a :func:`late_trend` record (or its None)."""
    if trend is None:
        return "validation: fewer than 3 validations in the last fifth of the steps"
    return (
        f"validation over the last fifth (steps {trend['from']}-{trend['to']}, "
        f"{trend['validations']} validations): {trend['slope_per_1000']:+.2f} a 1000 steps, "
        f"{trend['change']:+.2f} across, noise {trend['noise']:.2f}: "
        + ("flat" if trend["flat"] else "not flat")
    )


def seconds_per_step(train: list[dict], last: int = 20) -> float | None:
    """The median time a step took over the last ``last`` logging intervals of the last
    process (``seconds`` starts again with each resumed run; a validation lengthens one
    interval: hence the median); None before two records of that process."""
    restarts = [k for k in range(1, len(train)) if train[k]["seconds"] <= train[k - 1]["seconds"]]
    current = train[restarts[-1] if restarts else 0 :]
    rates = [
        (b["seconds"] - a["seconds"]) / (b["step"] - a["step"])
        for a, b in zip(current[:-1], current[1:], strict=True)
        if b["step"] > a["step"]
    ]
    return float(np.median(rates[-last:])) if rates else None


def progress_lines(train: list[dict], val: list[dict], steps: int) -> list[str]:
    """Where a run stands, from its log (as :func:`read_log` gives it): the last step, the pace
    and the time left (validations not counted), the last logged loss terms, and a table of
    every validation (the score, each kind's AUC@5 and matches a pair; adaptive LightGlue's on
    the same groups first, where the log has them), then the best step, the step
    :func:`pick_step` would evaluate and, once the last fifth has validations, the trend."""
    step = max([r["step"] for r in train + val] or [0])
    head = f"step {step} of {steps}"
    pace = seconds_per_step(train)
    if pace is not None and step < steps:
        head += f"; {pace:.1f} s a step lately, about {(steps - step) * pace / 3600:.1f} h to go"
        head += " (validations not counted)"
    lines = [head]
    if train:
        last = train[-1]
        terms = [f"{k} {last[k]:.3f}" for k in ("nll", "conf", "distill") if k in last]
        lines.append(f"loss at step {last['step']}: {last['total']:.3f} ({', '.join(terms)})")
    if not val:
        return [*lines, "no validation yet"]
    kinds = sorted({k for r in val for k, v in r["val"].items() if isinstance(v, dict)})
    columns = [(k, m) for k in kinds for m in ("auc@5", "matches_per_pair")]
    names = {"auc@5": "AUC@5", "matches_per_pair": "matches a pair"}

    def cells(record: dict) -> str:
        values = [record.get(k, {}).get(m) for k, m in columns]
        return " | ".join("" if v is None else f"{v:.2f}" for v in values)

    lines += [
        "| step | score | " + " | ".join(f"{k} {names[m]}" for k, m in columns) + " |",
        "|---" * (len(columns) + 2) + "|",
    ]
    reference = next((r["lightglue"] for r in val if "lightglue" in r), None)
    if reference is not None:
        score = "" if reference.get("score") is None else f"{reference['score']:.2f}"
        lines.append(f"| LightGlue | {score} | {cells(reference)} |")
    lines += [f"| {r['step']} | {r['val']['score']:.2f} | {cells(r['val'])} |" for r in val]
    best = max(val, key=lambda r: (r["val"]["score"], -r["step"]))
    lines.append(f"best score: step {best['step']} ({best['val']['score']:.2f})")
    if any(r["step"] > 0 for r in val):
        pick, why = pick_step(val)
        lines.append(f"to evaluate: step {pick}, {why}")
    if step >= steps * 0.8:
        lines.append(trend_message(late_trend(val, steps)))
    return lines


def status(config_path: Path | str) -> list[str]:
    """Where the run of a training config stands (``groupmatch train --status``): its log read,
    nothing written, so it may be asked while the run goes on (``progress_lines``). Imports no
    torch, so it answers at once."""
    conf = load_config(config_path)
    log_path = Path(conf["train"]["out_dir"]) / conf["train"]["log"]
    if not log_path.is_file():
        raise GroupmatchError(
            f"{log_path} does not exist: the run of {config_path} has not started "
            f"(groupmatch train --config {config_path} starts it)"
        )
    train_records, val_records = read_log(log_path)
    steps = int(conf["optim"]["steps"])
    return [f"{log_path}:", *progress_lines(train_records, val_records, steps)]


def plot_log(log_path: Path | str, png_path: Path | str) -> Path:
    """Write the curves of a training log as one PNG; returns its path."""
    train, val = read_log(log_path)
    losses = {}
    for term in ("nll", "conf", "distill"):  # the distillation's only where a run has it
        found = [r for r in train if r.get(term) is not None]
        if found:
            losses[term] = ([r["step"] for r in found], [r[term] for r in found])
    panels = [draw_curves(losses, "training loss")]
    kinds = sorted({k for r in val for k, v in r["val"].items() if isinstance(v, dict)})
    reference = next((r["lightglue"] for r in val if "lightglue" in r), {})
    metrics = ["auc@5", "precision", "recall"]
    lookalike = "lookalike_matches_per_pair"
    if any(lookalike in v for r in val for v in r["val"].values() if isinstance(v, dict)):
        metrics.append(lookalike)
    for metric in metrics:
        series = {}
        for kind in kinds:
            found = [r for r in val if metric in r["val"].get(kind, {})]
            series[kind] = ([r["step"] for r in found], [r["val"][kind][metric] for r in found])
        series = {k: v for k, v in series.items() if v[0] or metric != lookalike}
        for kind in list(series):
            if metric in reference.get(kind, {}) and series[kind][0]:
                span = [min(series[kind][0]), max(series[kind][0])]
                series[f"{kind}, LightGlue"] = (span, [reference[kind][metric]] * 2)
        panels.append(draw_curves(series, f"validation {metric}"))
    if len(panels) % 2:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.concatenate(panels[k : k + 2], 1) for k in range(0, len(panels), 2)]
    return write_picture(png_path, np.concatenate(rows, 0))


__all__ = [
    "late_trend",
    "pick_step",
    "plot_log",
    "progress_lines",
    "read_log",
    "seconds_per_step",
    "trend_message",
]
