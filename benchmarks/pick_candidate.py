"""The file of a training run to evaluate, by ``curves.pick_step`` (the rule docs/models.md sets
for version 4): prints its path, and on stderr the step and why. Given several runs (a run and
its continuations), each run's pick by that rule, then the best score of those (ties: the
first run given).

    .venv/bin/python benchmarks/pick_candidate.py out/training/v4/run
    .venv/bin/python benchmarks/pick_candidate.py out/training/v5/run out/training/v5-long/run
"""

from __future__ import annotations

import sys
from pathlib import Path

from groupmatch.training.curves import pick_step, read_log
from groupmatch.training.train import STEP_EXPORT


def main(runs: list[Path]) -> Path:
    picks = []
    for run in runs:
        val = read_log(run / "log.jsonl")[1]
        step, why = pick_step(val)
        score = next(r["val"]["score"] for r in val if r["step"] == step)
        picks.append((score, -len(picks), run, step, why))
    score, _, run, step, why = max(picks)
    path = run / STEP_EXPORT.format(step=step)
    if not path.is_file():
        sys.exit(f"error: {path} is missing (a run from before every validation was kept)")
    where = f"{run} " if len(runs) > 1 else ""
    print(f"{where}step {step}: {why}, score {score:.2f}", file=sys.stderr)
    return path


if __name__ == "__main__":
    print(main([Path(arg) for arg in sys.argv[1:]]))
