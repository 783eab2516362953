"""The overlap stage on synthetic scenes against their true co-visibility, by view spacing.

Each scene is ``groupmatch synth`` with a preset, a number of views and the degrees between
neighbouring views (views beyond one turn go on further rings). The truth is
``gt/covisibility.npy``: the D2-Net overlap of the depth maps' surface samples, the definition
the estimate follows. Per scene: Spearman and mean absolute error of the estimate over all pairs,
the share of pairs in (theta_min, theta_max), the recall of the truly co-visible pairs (truth >=
0.1) in ``pairs.txt`` with the default settings (all pairs below ``exhaustive_below``) and with
the retrieval shortlist alone (``--shortlist-top-k``), the pairs the shortlist keeps, and the
groups formed on the estimate and on the truth.

    .venv/bin/python benchmarks/bench_overlap_synth.py                 # occluded, repetitive
    .venv/bin/python benchmarks/bench_overlap_synth.py --spacings 25 --seeds 11 --presets occluded
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from bench_overlap_real import agreement, group_summary  # noqa: E402  (benchmarks/ sibling)

from groupmatch.features import extract
from groupmatch.io import list_feature_names
from groupmatch.retrieval import _conf, candidate_pairs, estimate_overlap, pairs_to_match
from groupmatch.synthetic import synthesize

ROOT = Path(__file__).resolve().parents[1]
FEATURES = {"type": "disk", "max_keypoints": 1024, "resize_max": 640}


def recall(pairs: list[tuple[str, str]], names: list[str], truth: np.ndarray) -> float:
    index = {n: i for i, n in enumerate(names)}
    kept = np.zeros_like(truth, bool)
    for a, b in pairs:
        kept[index[a], index[b]] = kept[index[b], index[a]] = True
    iu = np.triu_indices(len(names), 1)
    covisible = truth[iu] >= 0.1
    return float(kept[iu][covisible].mean()) if covisible.any() else float("nan")


def scene(
    work: Path,
    preset: str,
    num_images: int,
    spacing: float,
    seed: int,
    textures: Path | None = None,
    max_keypoints: int = 1024,
) -> Path:
    photos = f"-{textures.name}" if textures else ""
    out = work / f"{preset}{photos}-{num_images}-{spacing:g}deg-seed{seed}"
    if not (out / "gt" / "covisibility.npy").is_file():
        synthesize(
            out, num_images=num_images, seed=seed, preset=preset, spacing=spacing, textures=textures
        )
    features = out / f"features-{max_keypoints}.h5"
    if not features.is_file():
        conf = {**FEATURES, "max_keypoints": max_keypoints}
        extract(out / "images", features, conf, progress=False)
    return out, features


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["occluded", "repetitive"])
    parser.add_argument("--spacings", nargs="+", type=float, default=[10, 20, 30])
    parser.add_argument("--seeds", nargs="+", type=int, default=[5])
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--shortlist-top-k", type=int, default=8)
    parser.add_argument("--variants", nargs="*", default=['{"third_views": false}'])
    parser.add_argument("--textures", type=Path, help="Photos to texture the scenes with.")
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench_overlap_synth")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    print(
        "| scene | estimate | Spearman | MAE | in band (est. / true) | recall@0.1 pairs.txt "
        f"| recall@0.1 shortlist k={args.shortlist_top_k} (pairs kept) | groups (estimate) "
        "| groups (truth) | overlap s |"
    )
    print("|" + "---|" * 10)
    rows = []
    for preset in args.presets:
        for spacing in args.spacings:
            for seed in args.seeds:
                out, features = scene(
                    args.work,
                    preset,
                    args.images,
                    spacing,
                    seed,
                    args.textures,
                    args.max_keypoints,
                )
                names = list_feature_names(features)
                truth = np.load(out / "gt" / "covisibility.npy")
                short_conf = {"exhaustive_below": 0, "top_k": args.shortlist_top_k}
                shortlist = candidate_pairs(features, names, short_conf)
                for label in ["default", *args.variants]:
                    conf = {} if label == "default" else json.loads(label)
                    start = time.perf_counter()
                    candidates = candidate_pairs(features, names, conf)
                    estimate = estimate_overlap(features, names, conf, candidates=candidates)
                    seconds = time.perf_counter() - start
                    min_overlap = _conf(conf)["min_overlap"]
                    pairs = pairs_to_match(estimate, names, candidates, min_overlap)
                    short_estimate = estimate_overlap(
                        features, names, {**conf, **short_conf}, candidates=shortlist
                    )
                    short_pairs = pairs_to_match(short_estimate, names, shortlist, min_overlap)
                    m = agreement(estimate, truth)
                    m["recall_pairs"] = recall(pairs, names, truth)
                    m["recall_shortlist"] = recall(short_pairs, names, truth)
                    m["shortlist_kept"] = len(short_pairs) / (len(names) * (len(names) - 1) / 2)
                    rows.append({"scene": out.name, "estimate": label, **m})
                    print(
                        f"| {out.name} | {label} | {m['spearman']:.2f} | {m['mae']:.3f} "
                        f"| {m['band_estimate']:.2f} / {m['band_reference']:.2f} "
                        f"| {m['recall_pairs']:.2f} | {m['recall_shortlist']:.2f} "
                        f"({m['shortlist_kept']:.0%}) | {group_summary(estimate)} "
                        f"| {group_summary(truth)} | {seconds:.1f} |",
                        flush=True,
                    )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
