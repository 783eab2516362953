"""Milliseconds per source-target pair: one CoMatcher pass over M sources vs LightGlue pairwise.

DISK features of fountain-P11 images at 1024 px (2048 points, and the best 1024 of them): target
image 4, sources 0-3 (M = 3 uses 0-2), intra-group tracks of the sources from LightGlue. Adaptive
depth and width off for both; repeats interleaved, medians reported. CoMatcher rows:

- ``untrained``: the default (correlation on, zero gates, so Source/Target Cross are skipped);
- ``gated``: gates set non-zero, so Source/Target Cross run: the cost of a trained model;
- LightGlue ``pairwise`` runs each source-target pair on its own, ``batched`` all M in one batch.

    .venv/bin/python benchmarks/bench_comatcher_speed.py [--repeats 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from groupmatch.connecting import connect_group
from groupmatch.features.disk import DISK
from groupmatch.models.comatcher import CoMatcher, group_inputs, pair_matcher
from groupmatch.models.lightglue import LightGlue, pad_features

SCENE = Path(__file__).parents[1].parent / "shared" / "datasets" / "fountain-P11"
NO_ADAPT = {"depth_confidence": -1, "width_confidence": -1}


def extract(indices: list[int], n: int) -> list[dict]:
    extractor = DISK({"max_keypoints": n}, device="cpu")
    feats = []
    for k in indices:
        image = cv2.cvtColor(cv2.imread(str(SCENE / "images" / f"{k:04d}.jpg")), cv2.COLOR_BGR2RGB)
        h, w = image.shape[:2]
        s = 1024 / max(h, w)
        image = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        f = extractor(image)
        f["image_size"] = np.array([image.shape[1], image.shape[0]])
        feats.append(f)
    return feats


def top(f: dict, n: int) -> dict:
    keep = np.sort(np.argsort(-f["scores"], kind="stable")[:n])
    return {**f, "keypoints": f["keypoints"][keep], "descriptors": f["descriptors"][keep]}


def pair_inputs(pairs: list[tuple[dict, dict]]) -> dict:
    data = {}
    for side in (0, 1):
        batch = pad_features([p[side] for p in pairs])
        data.update({f"{k}{side}": v for k, v in batch.items()})
    return data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (cores are shared)")
    parser.add_argument("--points", type=int, nargs="*", default=[1024, 2048])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    all_feats = extract([0, 1, 2, 3, 4], max(args.points))
    lightglue = LightGlue(NO_ADAPT).eval()
    untrained = CoMatcher().eval()
    gated = CoMatcher().eval()
    with torch.no_grad():
        for block in (*gated.source_cross, *gated.target_cross):
            block.gate.fill_(0.1)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.repeats} repeats")
    header = (
        "| points | M | LightGlue pairwise ms/pair | LightGlue batched ms/pair | "
        "CoMatcher untrained ms/pair | ratio | CoMatcher gated ms/pair | ratio |"
    )
    print(header + "\n|" + "---|" * 8)
    for n in args.points:
        feats = [top(f, n) for f in all_feats]
        for m in (3, 4):
            sources, target = feats[:m], feats[4]
            tracks, _ = connect_group(sources, pair_matcher(lightglue))
            group = group_inputs(target, sources, tracks)
            singles = [pair_inputs([(s, target)]) for s in sources]
            batch = pair_inputs([(s, target) for s in sources])
            runs = {
                "pairwise": lambda singles=singles: [lightglue(d) for d in singles],
                "batched": lambda batch=batch: lightglue(batch),
                "untrained": lambda group=group: untrained(group),
                "gated": lambda group=group: gated(group),
            }
            times = {k: [] for k in runs}
            with torch.inference_mode():
                for fn in runs.values():  # warm-up
                    fn()
                for _ in range(args.repeats):
                    for key, fn in runs.items():
                        start = time.perf_counter()
                        fn()
                        times[key].append(time.perf_counter() - start)
            ms = {k: 1e3 * statistics.median(v) / m for k, v in times.items()}
            base = ms["pairwise"]
            print(
                f"| {n} | {m} | {base:.0f} | {ms['batched']:.0f} | {ms['untrained']:.0f} | "
                f"{ms['untrained'] / base:.2f}x | {ms['gated']:.0f} | {ms['gated'] / base:.2f}x |",
                flush=True,
            )


if __name__ == "__main__":
    main()
