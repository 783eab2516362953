"""The file of a training run to evaluate, by ``curves.pick_step`` (the rule docs/models.md sets
for version 4): prints its path, and on stderr the step and why.

    .venv/bin/python benchmarks/pick_candidate.py out/training/v4/run
"""

from __future__ import annotations

import sys
from pathlib import Path

from groupmatch.training.curves import pick_step, read_log
from groupmatch.training.train import STEP_EXPORT


def main(run: Path) -> Path:
    step, why = pick_step(read_log(run / "log.jsonl")[1])
    path = run / STEP_EXPORT.format(step=step)
    if not path.is_file():
        sys.exit(f"error: {path} is missing (a run from before every validation was kept)")
    print(f"step {step}: {why}", file=sys.stderr)
    return path


if __name__ == "__main__":
    print(main(Path(sys.argv[1])))
