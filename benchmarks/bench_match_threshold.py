"""Re-verify and re-map a finished run with only the matches above a score threshold.

For each threshold, the matches in ``RUN/matches.h5`` whose score is below it are dropped, the
COLMAP database is rebuilt (same cameras, seeded verification) and mapped again, and the model
is evaluated against the ground truth. Nothing is matched again, so a sweep takes seconds per
threshold. RUN is a finished ``reconstruct`` folder, e.g. one of ``bench_reconstruct.py``:

    .venv/bin/python benchmarks/bench_match_threshold.py \\
        out/bench_default/runs/fountain-P11/disk_lightglue \\
        ../shared/datasets/fountain-P11 --thresholds 0.1 0.3 0.5 0.7
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import h5py

from groupmatch.colmap_db import build_database, parse_camera
from groupmatch.config import load_config
from groupmatch.evaluate import evaluate
from groupmatch.mapping import reconstruct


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished reconstruct folder")
    parser.add_argument("scene", type=Path, help="folder with images/ and gt/")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.1, 0.3, 0.5, 0.7])
    args = parser.parse_args()
    config = load_config(args.run / "config.yaml")
    names = args.run.joinpath("images.txt").read_text().split()
    pairs = [
        tuple(line.split()) for line in args.run.joinpath("pairs.txt").read_text().splitlines()
    ]
    camera = parse_camera(config.camera.model, config.camera.params)
    images = args.scene / "images"
    print(f"{args.run}: {len(names)} images, {len(pairs)} pairs")
    print("| min score | inlier matches | registered | 3D points | track length | AUC@5 | AUC@10 |")
    print("|---|---|---|---|---|---|---|")
    for threshold in args.thresholds:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            filtered_matches(args.run / "matches.h5", tmp / "matches.h5", threshold)
            stats = build_database(
                images,
                args.run / "features.h5",
                tmp / "matches.h5",
                names,
                pairs,
                tmp / "database.db",
                camera,
                seed=config.seed,
                max_error=config.verification.max_error,
            )
            reconstruct(
                tmp / "database.db",
                images,
                tmp / "sparse",
                len(names),
                seed=config.seed,
                fix_intrinsics=camera is not None,
                mapper=config.mapping.mapper,
                num_threads=config.mapping.num_threads,
            )
            m = evaluate(tmp / "sparse" / "0", args.scene / "gt")
        print(
            f"| {threshold:g} | {stats['inliers']} | {m['registered']}/{m['total']} "
            f"| {m['num_points3D']} | {m['mean_track_length']:.2f} | {m['auc5']:.2f} "
            f"| {m['auc10']:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
