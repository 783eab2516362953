"""The SfM table: finished runs of bench_reconstruct.py, verified and mapped again with several
seeds, default (groupwise) against pairwise LightGlue on the same features and pairs.

For each scene and method folder under ``WORK/runs/<scene>/``, the run's own matches are
verified and mapped with each seed (``bench_match_threshold.remap`` at the run's score
threshold, so the matches are the run's), and the means over the seeds are printed with the
run's groups, CoMatcher passes and matching time per pair (connecting + matching, from its
summary.json), and the overlap and grouping time as a share of the matching time.

    .venv/bin/python benchmarks/bench_reconstruct.py --methods disk+lightglue disk+comatcher \\
        --reuse-features --work out/bench
    .venv/bin/python benchmarks/bench_sfm_seeds.py --work out/bench --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from bench_match_threshold import remap
from bench_reconstruct import REAL_SCENES, scene_dirs

from groupmatch.config import load_config

ROOT = Path(__file__).resolve().parents[1]
MEANS = ("registered", "num_points3D", "mean_track_length", "rot_err_median_deg", "auc5", "auc10")


def scene_folder(work: Path, scene: str) -> Path:
    """The folder holding the scene's ``gt/``."""
    return scene_dirs(scene, work)[1].parent


def seed_metrics(
    run: Path, scene: Path, seeds: list[int], gt: Path | None = None
) -> tuple[dict, list[dict]]:
    """The run's matches (at its score threshold) verified and mapped with each seed: the means
    of ``MEANS`` and each seed's metrics (against ``gt``, by default ``scene/gt``)."""
    threshold = load_config(run / "config.yaml").matcher.filter_threshold
    metrics = [remap(run, scene, threshold, seed, gt)[1] for seed in seeds]
    return {k: float(np.mean([m[k] for m in metrics])) for k in MEANS}, metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench")
    parser.add_argument("--scenes", nargs="+", default=list(REAL_SCENES))
    parser.add_argument("--methods", nargs="+", default=["disk_lightglue", "disk_comatcher"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    print(f"means over verification and mapping seeds {args.seeds}; NL 3D points, TL track length")
    print(
        "| scene | method | groups (sizes) | passes (pairs) | registered | NL | TL "
        "| rot. err. median (deg) | AUC@5 | AUC@10 | AUC@5 per seed | matching ms/pair "
        "| overlap / grouping, % of matching |"
    )
    print("|" + "---|" * 13)
    rows = []
    for scene in args.scenes:
        for method in args.methods:
            run = args.work / "runs" / scene / method
            if not (run / "summary.json").is_file():
                print(f"| {scene} | {method} | (no finished run in {run}) |")
                continue
            summary = json.loads((run / "summary.json").read_text())
            mean, metrics = seed_metrics(run, scene_folder(args.work, scene), args.seeds)
            t = summary["timings"]
            matching = t.get("matching", 0) + t.get("connecting", 0)
            ms = 1000 * matching / max(summary["pairs"], 1)
            share = (
                f"{100 * t['overlap'] / matching:.1f} / {100 * t.get('grouping', 0) / matching:.2f}"
            )
            sizes = summary.get("group_sizes")
            groups = (
                f"{summary['groups']} ({' '.join(f'{k}:{v}' for k, v in sizes.items())})"
                if sizes
                else "-"
            )
            passes = (
                f"{summary['passes']} ({summary['pass_pairs']} of {summary['pairs']})"
                if "passes" in summary
                else "-"
            )
            row = {"scene": scene, "method": method, **mean, "ms_per_pair": ms}
            row["auc5_per_seed"] = [m["auc5"] for m in metrics]
            rows.append(row)
            print(
                f"| {scene} | {method} | {groups} | {passes} "
                f"| {mean['registered']:.1f}/{metrics[0]['total']} | {mean['num_points3D']:.0f} "
                f"| {mean['mean_track_length']:.2f} | {mean['rot_err_median_deg']:.3f} "
                f"| {mean['auc5']:.2f} | {mean['auc10']:.2f} "
                f"| {' '.join(f'{m:.2f}' for m in row['auc5_per_seed'])} | {ms:.0f} | {share} |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
