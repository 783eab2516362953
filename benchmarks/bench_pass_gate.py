"""How well the overlap estimate tells look-alike pairs from co-visible ones (pass gate).

For each real scene whose label cache the training built (``out/real/<scene>``: the pipeline's
overlap stage on its DISK features, and the reference geometry), the pipeline's pairs are split
by their reference co-visibility (``tracks.track_covisibility`` of the reference points):
look-alike (at most 0.02, the training's ``lookalike_max_covisibility``), co-visible (at least
0.1) and the rest.
For each threshold X the table gives the share of each kind the estimate puts under X: the pairs
``matcher.pass_min_overlap: X`` would take out of the passes (matched by LightGlue alone).

    .venv/bin/python benchmarks/bench_pass_gate.py --scenes kangaroo milk     # the tuning split

It reads what the caches hold and computes no features: seconds a scene.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from groupmatch.io import read_pairs
from groupmatch.reference import REFERENCE, read_reference, reference_covisibility

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "out" / "real"
LOOKALIKE, COVISIBLE = 0.02, 0.1


def pair_kinds(scene_dir: Path) -> dict[str, np.ndarray]:
    """The estimate (max either way) of the scene's pipeline pairs, by reference kind."""
    ref = read_reference(scene_dir / REFERENCE)
    truth = reference_covisibility(ref)
    ref_index = {n: i for i, n in enumerate(ref["names"])}
    names = (scene_dir / "overlap" / "images.txt").read_text().split("\n")
    index = {n: i for i, n in enumerate(n for n in names if n)}
    estimate = np.load(scene_dir / "overlap" / "overlap.npy", allow_pickle=False)
    rows = []
    for a, b in read_pairs(scene_dir / "overlap" / "pairs.txt"):
        i, j = index[a], index[b]
        rows.append((max(estimate[i, j], estimate[j, i]), truth[ref_index[a], ref_index[b]]))
    est, cov = np.array(rows).T if rows else (np.zeros(0), np.zeros(0))
    return {
        "look-alike": est[cov <= LOOKALIKE],
        "between": est[(cov > LOOKALIKE) & (cov < COVISIBLE)],
        "co-visible": est[cov >= COVISIBLE],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=["kangaroo", "milk"])
    parser.add_argument("--thresholds", nargs="+", type=float, default=[0.05, 0.1, 0.2, 0.3])
    parser.add_argument("--cache", type=Path, default=CACHE)
    args = parser.parse_args()
    cols = " | ".join(f"under {x:g}" for x in args.thresholds)
    print(f"| scene | pairs | kind | pairs of the kind | median estimate | {cols} |")
    print("|" + "---|" * (5 + len(args.thresholds)))
    for scene in args.scenes:
        kinds = pair_kinds(args.cache / scene)
        total = sum(len(v) for v in kinds.values())
        for kind, est in kinds.items():
            shares = " | ".join(
                f"{(est < x).mean():.2f}" if len(est) else "-" for x in args.thresholds
            )
            median = f"{np.median(est):.3f}" if len(est) else "-"
            print(f"| {scene} | {total} | {kind} | {len(est)} | {median} | {shares} |")


if __name__ == "__main__":
    main()
