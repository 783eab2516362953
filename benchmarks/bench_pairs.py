"""Pair selection above ``exhaustive_below``: recall of the co-visible pairs against pairs matched.

Synthetic scenes of many views (``groupmatch synth``, views beyond one turn on further rings)
with their true co-visibility, DISK features. For each shortlist size ``top_k`` the overlap
stage runs as the pipeline runs it (shortlist, geometric check, tracks, ``pairs.txt`` = the
candidates and the pairs sharing tracks above ``min_overlap``), and its pairs are compared with
two references:

- **covisible**: the pairs whose true co-visibility is at least ``--min-truth`` (0.3, the pairs
  that clearly overlap);
- **verified**: the pairs that matching every pair verifies: the overlap stage's geometric check
  (mutual nearest neighbours, MAGSAC) on all pairs, with at least its ``min_inliers`` inliers;
- **exhaustive** (``--exhaustive``; slow: LightGlue on every pair): the pairs that
  ``groupmatch reconstruct --pairs exhaustive --matcher lightglue`` verifies on the same features
  (COLMAP's two-view geometry, 15 inliers or more, COLMAP's own minimum), the issue's reference.
  The run is kept in the scene's folder (``exhaustive-lightglue``) and resumes. Its pairs with
  ``--strong`` (100) inliers or more are one more column per threshold given (``--strong 30 50
  100``): the pairs that hold a model together, without the wide pairs that barely pass.

Per scene and ``top_k``: pairs matched per image (pairs / images), recall of each reference,
and the overlap stage's time. ``top_k`` 20 is the pipeline's default.

    .venv/bin/python benchmarks/bench_pairs.py                        # 60, 100, 200 views
    .venv/bin/python benchmarks/bench_pairs.py --images 100 --top-k 10 20 --seeds 21
    .venv/bin/python benchmarks/bench_pairs.py --images 100 200 --top-k 20 --seeds 21 --exhaustive
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from groupmatch.colmap_db import verified_pairs
from groupmatch.config import load_config
from groupmatch.features import extract
from groupmatch.io import list_feature_names
from groupmatch.pipeline import reconstruct, start_from_features
from groupmatch.retrieval import (
    _check_features,
    _conf,
    candidate_pairs,
    check_tracks,
    overlap_and_pairs,
    pairs_to_match,
)
from groupmatch.synthetic import synthesize

ROOT = Path(__file__).resolve().parents[1]


def synthetic_scene(
    work: Path, preset: str, num_images: int, seed: int, size: tuple[int, int], max_keypoints: int
) -> tuple[Path, Path]:
    """A synthetic scene (views 10 degrees apart, further rings beyond one turn) and its DISK
    features, each made once under ``work``."""
    out = work / f"{preset}-{num_images}-{size[0]}x{size[1]}-seed{seed}"
    if not (out / "gt" / "covisibility.npy").is_file():
        synthesize(out, num_images=num_images, seed=seed, preset=preset, size=size)
    features = out / f"disk-{max_keypoints}.h5"
    conf = {"type": "disk", "max_keypoints": max_keypoints, "resize_max": None}
    extract(out / "images", features, conf, progress=False)  # skips what is done
    return out, features


def pair_recall(pairs: set[tuple[int, int]], reference: set[tuple[int, int]]) -> float:
    """The share of ``reference`` pairs (i < j) among ``pairs``."""
    return len(pairs & reference) / len(reference) if reference else float("nan")


def verified_by_checking_all(features: Path, names: list[str]) -> set[tuple[int, int]]:
    """The pairs the overlap stage's geometric check verifies when it checks every pair."""
    conf = _conf({})
    feats = [_check_features(features, n, conf["num_check_features"]) for n in names]
    every = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    return set(check_tracks(feats, every, conf)[1])


def verified_by_exhaustive_matching(
    scene: Path, features: Path, names: list[str], max_keypoints: int
) -> dict[tuple[int, int], int]:
    """The pairs that ``--pairs exhaustive --matcher lightglue`` verifies on ``features`` (15
    inliers or more) with their inliers, from a run kept in ``scene/exhaustive-lightglue``."""
    out = scene / "exhaustive-lightglue"
    settings = {"type": "disk", "max_keypoints": max_keypoints}  # no resize at these sizes
    every_pair = {"pairs": {"mode": "exhaustive"}, "matcher": {"type": "lightglue"}}
    config = load_config(None, {"features": settings, **every_pair})
    if not (out / "config.yaml").is_file():
        start_from_features(out, features, config)
    if not (out / "database.db").is_file():  # written whole after verification: no mapping needed
        reconstruct(scene / "images", out, config, progress=False)
    index = {name: i for i, name in enumerate(names)}
    verified = verified_pairs(out / "database.db", 15)
    return {tuple(sorted((index[a], index[b]))): n for (a, b), n in verified.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", nargs="+", type=int, default=[60, 100, 200])
    parser.add_argument("--top-k", nargs="+", type=int, default=[10, 15, 20])
    parser.add_argument("--presets", nargs="+", default=["easy"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[7])
    parser.add_argument("--min-truth", type=float, default=0.3)
    parser.add_argument("--expand", nargs="+", type=int, default=[20], help="expand settings")
    parser.add_argument("--max-keypoints", type=int, default=512)
    parser.add_argument("--size", nargs=2, type=int, default=[320, 240])
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench_pairs")
    parser.add_argument("--json", type=Path)
    parser.add_argument(
        "--strong", nargs="+", type=int, default=[100], help="inliers of a strong pair"
    )
    parser.add_argument(
        "--exhaustive",
        action="store_true",
        help="Also the pairs LightGlue verifies when every pair is matched (slow).",
    )
    args = parser.parse_args()

    strong_heads = "".join(f"| recall, LightGlue on all pairs, {t}+ inliers " for t in args.strong)
    print(
        "| scene | top_k | expand | pairs / image | recall, co-visible >= "
        f"{args.min_truth:g} | recall, verified by all pairs | recall, LightGlue on all pairs "
        f"{strong_heads}| overlap s |"
    )
    print("|" + "---|" * (8 + len(args.strong)))
    rows = []
    for preset in args.presets:
        for n in args.images:
            for seed in args.seeds:
                out, features = synthetic_scene(
                    args.work, preset, n, seed, tuple(args.size), args.max_keypoints
                )
                names = list_feature_names(features)
                truth = np.load(out / "gt" / "covisibility.npy")
                iu = zip(*np.triu_indices(len(names), 1), strict=True)
                covisible = {(int(i), int(j)) for i, j in iu if truth[i, j] >= args.min_truth}
                verified = verified_by_checking_all(features, names)
                inliers = (
                    verified_by_exhaustive_matching(out, features, names, args.max_keypoints)
                    if args.exhaustive
                    else None
                )
                exhaustive = None if inliers is None else set(inliers)
                strong = {
                    t: None if inliers is None else {p for p, n in inliers.items() if n >= t}
                    for t in args.strong
                }
                for k, expand in [(k, e) for k in args.top_k for e in args.expand]:
                    conf = {"top_k": k, "expand": expand}
                    start = time.perf_counter()
                    candidates = candidate_pairs(features, names, conf)
                    estimate, added = overlap_and_pairs(features, names, conf, None, candidates)
                    checked = sorted(set(candidates) | set(added))  # as retrieval.run
                    found = pairs_to_match(estimate, names, checked, _conf(conf)["min_overlap"])
                    seconds = time.perf_counter() - start
                    index = {name: i for i, name in enumerate(names)}
                    pairs = {tuple(sorted((index[a], index[b]))) for a, b in found}
                    row = {
                        "scene": out.name,
                        "images": len(names),
                        "top_k": k,
                        "expand": expand,
                        "pairs": len(pairs),
                        "pairs_per_image": len(pairs) / len(names),
                        "covisible": len(covisible),
                        "verified": len(verified),
                        "recall_covisible": pair_recall(pairs, covisible),
                        "recall_verified": pair_recall(pairs, verified),
                        "exhaustive": None if exhaustive is None else len(exhaustive),
                        "recall_exhaustive": None
                        if exhaustive is None
                        else pair_recall(pairs, exhaustive),
                        "strong": {t: None if r is None else len(r) for t, r in strong.items()},
                        "recall_strong": {
                            t: None if r is None else pair_recall(pairs, r)
                            for t, r in strong.items()
                        },
                        "seconds": seconds,
                    }
                    rows.append(row)
                    lightglue = (
                        "-"
                        if exhaustive is None
                        else f"{row['recall_exhaustive']:.3f} ({len(exhaustive)})"
                    )
                    strong_cells = "".join(
                        "| - " if r is None else f"| {row['recall_strong'][t]:.3f} ({len(r)}) "
                        for t, r in strong.items()
                    )
                    print(
                        f"| {out.name} | {k} | {expand} | {row['pairs_per_image']:.1f} "
                        f"| {row['recall_covisible']:.3f} ({len(covisible)}) "
                        f"| {row['recall_verified']:.3f} ({len(verified)}) "
                        f"| {lightglue} {strong_cells}| {seconds:.1f} |",
                        flush=True,
                    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
