"""Overlap estimation and grouping: group sizes per score normalisation, and their cost as a
share of the matching time.

For each scene: DISK features (1024 keypoints), the overlap estimate, Algorithm 1 with
``score_norm`` degree (the paper as printed) and group, and the LightGlue time per pair measured
on a sample of the scene's pairs, times the number of pairs to match. Prints a Markdown table.

    .venv/bin/python benchmarks/bench_grouping.py
    .venv/bin/python benchmarks/bench_grouping.py --scenes synth-200 --size 320x240
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np

from groupmatch.features import extract
from groupmatch.grouping import group_images
from groupmatch.io import read_features, read_pairs
from groupmatch.matching import LightGlueMatcher
from groupmatch.retrieval import run as run_retrieval
from groupmatch.synthetic import synthesize

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
SYNTH = {"synth-occluded-30": ("occluded", 30), "synth-200": ("occluded", 200)}


def histogram(groups) -> str:
    sizes = Counter(len(g) for g in groups)
    return " ".join(f"{k}:{sizes[k]}" for k in sorted(sizes))


def scene_images(name: str, work: Path, size: tuple[int, int]) -> Path:
    if name in SYNTH:
        preset, n = SYNTH[name]
        out = work / f"{name}-{size[0]}x{size[1]}"
        if not (out / "gt").is_dir():
            synthesize(out, num_images=n, seed=0, preset=preset, size=size)
        return out / "images"
    return DATASETS / name / "images"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--scenes",
        nargs="+",
        default=["fountain-P11", "Herz-Jesus-P8", "templeRing", "synth-occluded-30", "synth-200"],
    )
    parser.add_argument("--size", default="320x240", help="synthetic image size")
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--sample-pairs", type=int, default=8)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench_grouping")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))

    print(
        "| scene | images | pairs | groups (degree) | sizes (degree) | groups (group) "
        "| sizes (group) | overlap s | grouping s | est. matching s | share | peak MiB |"
    )
    print("|" + "---|" * 12)
    for scene in args.scenes:
        images = scene_images(scene, args.work, size)
        out = args.work / scene
        out.mkdir(parents=True, exist_ok=True)
        feats_path, names, _ = extract(
            images,
            out / "features.h5",
            {"type": "disk", "max_keypoints": 1024, "resize_max": args.resize_max},
            progress=False,
        )
        tracemalloc.start()
        start = time.perf_counter()
        paths = run_retrieval(feats_path, out, overwrite=True)
        t_overlap = time.perf_counter() - start
        overlap = np.load(paths["overlap"])
        start = time.perf_counter()
        groups = {norm: group_images(overlap, score_norm=norm) for norm in ("degree", "group")}
        t_group = (time.perf_counter() - start) / 2
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()

        pairs = read_pairs(paths["pairs"])
        matcher = LightGlueMatcher({"batch_size": 1}, device="cpu")
        rng = np.random.default_rng(0)
        sample = [
            pairs[i] for i in rng.choice(len(pairs), min(args.sample_pairs, len(pairs)), False)
        ]
        times = []
        for a, b in sample:
            f0, f1 = read_features(feats_path, a), read_features(feats_path, b)
            start = time.perf_counter()
            matcher([(f0, f1)])
            times.append(time.perf_counter() - start)
        t_match = float(np.median(times)) * len(pairs)
        share = (t_overlap + t_group) / t_match * 100
        deg, grp = groups["degree"], groups["group"]
        print(
            f"| {scene} | {len(names)} | {len(pairs)} | {len(deg)} | {histogram(deg)} "
            f"| {len(grp)} | {histogram(grp)} "
            f"| {t_overlap:.1f} | {t_group:.3f} | {t_match:.0f} | {share:.1f}% | {peak:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
