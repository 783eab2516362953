"""Re-verify and re-map a finished run with only the matches above a score threshold.

For each threshold, the matches in ``RUN/matches.h5`` whose score is below it are dropped, the
COLMAP database is rebuilt (same cameras, seeded verification) and mapped again, and the model
is evaluated against the ground truth. Nothing is matched again, so a sweep takes seconds per
threshold. ``--seeds`` repeats verification and mapping with other seeds and reports the means
(and each seed's AUC@5), which separates a matcher's effect from the spread of RANSAC and the
mapper. RUN is a finished ``reconstruct`` folder, e.g. one of ``bench_reconstruct.py``:

    .venv/bin/python benchmarks/bench_match_threshold.py \\
        out/bench_default/runs/fountain-P11/disk_lightglue \\
        ../shared/datasets/fountain-P11 --thresholds 0.1 0.3 0.5 0.7 --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import h5py
import numpy as np

from groupmatch.colmap_db import build_database, parse_camera
from groupmatch.config import load_config
from groupmatch.evaluate import evaluate
from groupmatch.mapping import reconstruct
from groupmatch.pipeline import run_pairs

MEANS = ("num_points3D", "mean_track_length", "auc5", "auc10")


def filtered_matches(src: Path, dst: Path, threshold: float) -> None:
    """Copy hloc-layout matches, with every match scoring below ``threshold`` removed."""
    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:

        def copy(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset) and name.endswith("matches0"):
                scores_name = name.removesuffix("matches0") + "matching_scores0"
                matches, scores = obj[()], fin[scores_name][()]
                matches[scores < threshold] = -1
                fout[name], fout[scores_name] = matches, scores

        fin.visititems(copy)


def remap(
    run: Path, scene: Path, threshold: float, seed: int, gt: Path | None = None
) -> tuple[dict, dict]:
    """Verification and mapping of the matches of ``run`` scoring at least ``threshold``, with
    ``seed``, the run's cameras (one per photo where its config says so): (database
    statistics, metrics against the ground truth ``gt``, by default ``scene/gt``)."""
    config = load_config(run / "config.yaml")
    names = run.joinpath("images.txt").read_text().split()
    pairs = run_pairs(run)  # the run's own order and directions: seed 0 is its own model
    camera = parse_camera(config.camera.model, config.camera.params)
    images = scene / "images"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        filtered_matches(run / "matches.h5", tmp / "matches.h5", threshold)
        stats = build_database(
            images,
            run / "features.h5",
            tmp / "matches.h5",
            names,
            pairs,
            tmp / "database.db",
            camera,
            seed=seed,
            max_error=config.verification.max_error,
            per_image=config.camera.mode == "per_image",
        )
        reconstruct(
            tmp / "database.db",
            images,
            tmp / "sparse",
            len(names),
            seed=seed,
            fix_intrinsics=camera is not None,
            mapper=config.mapping.mapper,
            num_threads=config.mapping.num_threads,
        )
        return stats, evaluate(tmp / "sparse" / "0", gt or scene / "gt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished reconstruct folder")
    parser.add_argument("scene", type=Path, help="folder with images/ and gt/")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.1, 0.3, 0.5, 0.7])
    parser.add_argument("--seeds", type=int, nargs="+", help="default: the run's seed")
    args = parser.parse_args()
    seeds = args.seeds or [load_config(args.run / "config.yaml").seed]
    pairs = len(run_pairs(args.run))
    print(f"{args.run}: {pairs} pairs, seeds {seeds}; means over the seeds")
    print(
        "| min score | inlier matches | registered | 3D points | track length | AUC@5 | AUC@10 "
        "| AUC@5 per seed |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for threshold in args.thresholds:
        runs = [remap(args.run, args.scene, threshold, seed) for seed in seeds]
        metrics = [m for _, m in runs]
        mean = {k: np.mean([m[k] for m in metrics]) for k in MEANS}
        registered = "-".join(str(r) for r in sorted({m["registered"] for m in metrics}))
        per_seed = " ".join(f"{m['auc5']:.2f}" for m in metrics)
        print(
            f"| {threshold:g} | {runs[0][0]['inliers']} | {registered}/{metrics[0]['total']} "
            f"| {mean['num_points3D']:.0f} | {mean['mean_track_length']:.2f} "
            f"| {mean['auc5']:.2f} | {mean['auc10']:.2f} | {per_seed} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
