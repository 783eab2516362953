"""Match precision of finished runs against the true cameras, before verification.

For each scene and method folder under ``WORK/runs/<scene>/`` (runs of ``bench_reconstruct.py``),
every pair of the run's ``pairs.txt`` is read from its ``matches.h5`` (connecting's and
matching's matches, what verification is given), and a match counts as correct when its
symmetric epipolar distance under the true cameras is below ``--px`` pixels (the quadruplet
benchmark's test for real scenes). Printed per run: pairs, matches, correct, wrong, precision;
and against the first method, the change in correct and in wrong matches. The methods of a
scene must share features (``--reuse-features``) for the counts to compare.

With ``--pose-seeds N`` each pair's matches are also verified as the quadruplet benchmark
verifies them (COLMAP's two-view geometry with the true camera, N RANSAC seeds) and the
relative poses' AUC@5/10/20 against the true ones is printed: what the matches give before
the mapper (a pair with fewer than 15 inliers counts as failed).

With ``--passes`` only the pairs that a CoMatcher pass matched in one of the methods' runs
count (every method on those same pairs): where a groupwise run and LightGlue's can differ by
more than the intra-group pairs' verification.

    .venv/bin/python benchmarks/bench_match_precision.py --work out/bench \\
        --scenes fountain-P11 Herz-Jesus-P8 templeRing \\
        --methods disk_lightglue disk_comatcher disk_comatcher_v2w98
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from bench_quadruplets import camera, correct_matches, pose_error
from bench_reconstruct import REAL_SCENES
from bench_sfm_seeds import scene_folder

from groupmatch.colmap_db import verify_pair
from groupmatch.evaluate import pose_auc
from groupmatch.io import (
    names_to_pair,
    pair_contexts,
    read_features,
    read_matches_of_pairs,
    read_pairs,
)
from groupmatch.synthetic.geometry import load_ground_truth

ROOT = Path(__file__).resolve().parents[1]


def run_counts(
    run: Path, gt: dict, px: float, pose_seeds: int = 0, only: set | None = None
) -> tuple[int, int, int, list]:
    """(pairs, matches, correct, pose errors) over the pairs of one run (those in ``only``
    when given); the errors (degrees, ``pose_seeds`` a pair) of the pairs' verified relative
    poses, empty when 0 seeds."""
    pairs = [p for p in read_pairs(run / "pairs.txt") if only is None or tuple(p) in only]
    names = {n for p in pairs for n in p}
    keypoints = {n: read_features(run / "features.h5", n)["keypoints"] for n in names}
    matches = correct = 0
    errors = []
    for (a, b), (idx, _) in zip(
        pairs, read_matches_of_pairs(run / "matches.h5", pairs), strict=True
    ):
        x0, x1 = keypoints[a][idx[:, 0]], keypoints[b][idx[:, 1]]
        matches += len(idx)
        correct += int(correct_matches(x0, x1, gt[a], gt[b], None, px).sum())
        cam_a, cam_b = (camera(gt[a]), camera(gt[b])) if pose_seeds else (None, None)
        for seed in range(pose_seeds):
            tvg = verify_pair(cam_a, keypoints[a], cam_b, keypoints[b], idx, seed=seed)
            errors.append(pose_error(tvg, gt[a], gt[b]))
    return len(pairs), matches, correct, errors


def pass_pairs(runs: list[Path]) -> set[tuple[str, str]]:
    """The pairs (as the runs' ``pairs.txt`` orders them) that a CoMatcher pass matched in
    any of ``runs`` (their stored context names sources)."""
    found = set()
    for run in runs:
        contexts = pair_contexts(run / "matches.h5")
        for a, b in read_pairs(run / "pairs.txt"):
            context = contexts.get(names_to_pair(a, b)) or contexts.get(names_to_pair(b, a))
            if context and "sources" in json.loads(context):
                found.add((a, b))
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench")
    parser.add_argument("--scenes", nargs="+", default=list(REAL_SCENES))
    parser.add_argument("--methods", nargs="+", default=["disk_lightglue", "disk_comatcher"])
    parser.add_argument(
        "--px", type=float, default=3.0, help="epipolar distance of a correct match"
    )
    parser.add_argument(
        "--pose-seeds", type=int, default=0, help="RANSAC seeds a pair for the pose AUC (0: none)"
    )
    parser.add_argument(
        "--passes",
        action="store_true",
        help="count only the pairs a CoMatcher pass matched in one of the methods' runs",
    )
    args = parser.parse_args()
    poses = " pair-pose AUC@5 / 10 / 20 |" if args.pose_seeds else ""

    print(f"symmetric epipolar distance < {args.px} px under the true cameras, all pairs matched")
    print(
        "| scene | method | pairs | matches | correct | wrong | precision % "
        f"| correct vs {args.methods[0]} | wrong vs {args.methods[0]} |{poses}"
    )
    print("|" + "---|" * (9 + bool(poses)))
    missing = []
    for scene in args.scenes:
        gt = load_ground_truth(scene_folder(args.work, scene))
        base = None
        runs = [args.work / "runs" / scene / m for m in args.methods]
        present = [run for run in runs if (run / "matches.h5").is_file()]
        only = pass_pairs(present) if args.passes else None
        for method, run in zip(args.methods, runs, strict=True):
            if not (run / "matches.h5").is_file():
                print(f"| {scene} | {method} | (no run in {run}) |")
                missing.append(run)
                continue
            pairs, matches, correct, errors = run_counts(run, gt, args.px, args.pose_seeds, only)
            wrong = matches - correct
            if method == args.methods[0]:
                base = (correct, wrong)
            change = [  # against the first method's run only: "-" where it has none
                f"{100 * (now / max(then, 1) - 1):+.1f}%" if base else "-"
                for now, then in zip((correct, wrong), base or (0, 0), strict=True)
            ]
            print(
                f"| {scene} | {method} | {pairs} | {matches} | {correct} | {wrong} | "
                f"{100 * correct / max(matches, 1):.2f} | {change[0]} | {change[1]} |"
                + (
                    " " + " / ".join(f"{v:.2f}" for v in pose_auc(np.array(errors))) + " |"
                    if poses
                    else ""
                ),
                flush=True,
            )
    if missing:  # the table stands, but a script that asked for these rows must not go on
        raise SystemExit(
            f"error: no matches.h5 in {', '.join(map(str, missing))}: run bench_reconstruct.py "
            "for those scenes and methods first"
        )


if __name__ == "__main__":
    main()
