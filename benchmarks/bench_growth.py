"""How each stage of the default pipeline grows with the number of images.

Synthetic scenes of N views (``groupmatch synth``: 10 degrees apart, further rings beyond one
turn) at a small resolution, DISK 512, the default pipeline (CoMatcher, retrieval shortlist above
``exhaustive_below``, incremental mapping), one ``groupmatch reconstruct`` process per scene.
Per stage and N: the time (``summary.json`` timings) and the peak resident memory of the process
during the stage (``peak_memory_mb``: what earlier stages hold and did not give back counts too;
Ray workers not counted), then the exponent b of a least-squares fit t ~ N^b, and the exponent
c of t ~ P^c against the pairs P the run matched: the scenes' cameras circle one room, so the
partners of an image grow with N, and a stage linear in the pairs it works on shows c near 1
where its b is larger. For reference, N log N over the same N has the exponent printed in the
last row. The peak memory holds the process's fixed part (Python, torch, the models: about
0.5 GB), so its growth is read from the memory added per added image between consecutive N:
constant for linear growth, rising for faster growth (the last column: the last step's slope
over the first's).

    .venv/bin/python benchmarks/bench_growth.py                       # N = 25, 50, 100, 200
    .venv/bin/python benchmarks/bench_growth.py --images 25 50 --json out/bench_growth/small.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from groupmatch.synthetic import synthesize

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("features", "overlap", "grouping", "connecting", "matching", "verification", "mapping")


def exponent(ns: list[int], values: list[float]) -> float:
    """b of the least-squares line log v = a + b log N (NaN with fewer than two positive v)."""
    ok = [(n, v) for n, v in zip(ns, values, strict=True) if v and v > 0]
    if len(ok) < 2:
        return float("nan")
    x, y = np.log([n for n, _ in ok]), np.log([v for _, v in ok])
    return float(np.polyfit(x, y, 1)[0])


def run_scene(work: Path, n: int, seed: int, size: tuple[int, int], max_keypoints: int) -> dict:
    scene = work / f"scene-{n}"
    if not (scene / "gt" / "covisibility.npy").is_file():
        synthesize(scene, num_images=n, seed=seed, size=size)
    out = work / f"out-{n}"
    if not (out / "summary.json").is_file():
        cmd = [sys.executable, "-m", "groupmatch_cli.main", "reconstruct", str(scene / "images")]
        cmd += [str(out), "--max-keypoints", str(max_keypoints), "--resize-max", str(max(size))]
        subprocess.run(cmd + ["--quiet"], check=True)
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", nargs="+", type=int, default=[25, 50, 100, 200])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--size", nargs=2, type=int, default=[320, 240])
    parser.add_argument("--max-keypoints", type=int, default=512)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench_growth")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    ns = sorted(args.images)
    summaries = {n: run_scene(args.work, n, args.seed, tuple(args.size), args.max_keypoints)
                 for n in ns}  # fmt: skip

    head = " | ".join(f"N={n}" for n in ns)
    steps = " | ".join(f"{a}-{b}" for a, b in zip(ns, ns[1:], strict=False))
    print(
        f"| stage | time (s): {head} | exponent in N | exponent in pairs "
        f"| peak memory (MB): {head} "
        f"| MB per added image: {steps} | last / first |"
    )
    print("|" + "---|" * (3 * len(ns) + 3))
    pairs = [summaries[n]["pairs"] for n in ns]
    rows = []
    for stage in STAGES:
        t = [summaries[n]["timings"].get(stage) for n in ns]
        m = [(summaries[n].get("peak_memory_mb") or {}).get(stage) for n in ns]
        slopes = [
            (m[k + 1] - m[k]) / (ns[k + 1] - ns[k]) if None not in (m[k], m[k + 1]) else None
            for k in range(len(ns) - 1)
        ]
        ratio = slopes[-1] / slopes[0] if slopes and slopes[0] and slopes[-1] else float("nan")
        row = {"stage": stage, "seconds": t, "memory_mb": m, "mb_per_image": slopes,
               "time_exponent": exponent(ns, t), "pairs_exponent": exponent(pairs, t),
               "memory_slope_ratio": ratio}  # fmt: skip
        rows.append(row)
        fmt = " | ".join("-" if v is None else f"{v:.1f}" for v in t)
        mem = " | ".join("-" if v is None else f"{v:.0f}" for v in m)
        per = " | ".join("-" if v is None else f"{v:.2f}" for v in slopes)
        print(
            f"| {stage} | {fmt} | {row['time_exponent']:.2f} | {row['pairs_exponent']:.2f} "
            f"| {mem} | {per} | {ratio:.2f} |"
        )
    nlogn = exponent(ns, [n * np.log(n) for n in ns])
    blank = " | ".join("" for _ in ns)
    blank_steps = " | ".join("" for _ in ns[1:])
    print(f"| N log N | {blank} | {nlogn:.2f} | | {blank} | {blank_steps} | |")
    print()
    print("| N | registered | pairs | pairs / image | passes | total s |")
    print("|---|---|---|---|---|---|")
    for n in ns:
        s = summaries[n]
        total = sum(v for v in s["timings"].values() if v)
        print(f"| {n} | {s['registered']} | {s['pairs']} | {s['pairs'] / n:.1f} "
              f"| {s.get('passes', '-')} | {total:.0f} |")  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "summaries": summaries}, indent=1))


if __name__ == "__main__":
    main()
