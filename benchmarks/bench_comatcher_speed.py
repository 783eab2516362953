"""Milliseconds per source-target pair: one CoMatcher pass over M sources vs LightGlue pairwise.

DISK features of fountain-P11 images at 1024 px (2048 points, and the best 1024 of them): target
image 4, sources 0-3 (M = 3 uses 0-2), intra-group tracks of the sources from the pipeline's
LightGlue matcher. Repeats interleaved, medians reported; ``stop`` is the number of layers run
(mean over the pairs). Columns:

- LightGlue pairwise, each source-target pair on its own: ``full`` (adaptivity off) and
  ``adaptive`` (depth 0.95 and width 0.99, the defaults the pipeline matches pairs with: the
  baseline the ratios are taken against);
- CoMatcher ``full``: untrained, adaptive depth off (all 9 layers);
- CoMatcher ``adaptive``: the default (adaptive depth and width, correlation on, zero gates, so
  Source and Target Cross are skipped);
- CoMatcher ``no correlation``: the same with the correlation off (then it is pairwise adaptive
  LightGlue in one pass);
- CoMatcher ``gated``: adaptive with random non-zero gates, so Source and Target Cross run: the
  cost of a trained model; with ``--weights`` a trained multi-view file instead (its blocks, gates
  and confidence heads).

``--source-window K`` gives the gated model the local Source Cross (K points around each track
mate, only tracked points updated; ``CoMatcher(source_window=K)``).
``--depth-confidence D`` gives the gated model another adaptive depth threshold (deeper passes
for D above 0.95).

``--gate-layers`` adds a second table: the gated model with the blocks of only some layers kept
(the others' gates set to zero, so inference skips them), e.g. ``--gate-layers 0-8 0-2 6-8 0,4,8``:
what a model trained with ``model.layers`` (a subset of the layers carrying Source/Target Cross)
costs. Further ``--weights`` files are timed in the same table, in the same interleaved
repeats (with ``--depth-confidence`` when given, else each file's own threshold), and so is the
first file with each ``--skip-confident-pairs`` value (``CoMatcher(skip_confident_pairs=V)``).

    .venv/bin/python benchmarks/bench_comatcher_speed.py [--repeats 3] [--threads 1]
        [--weights out/training/v2/run/comatcher_mv_best.pt] [--gate-layers 0-8 6-8]
        [--source-window 1] [--depth-confidence 0.98]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from groupmatch.connecting import connect_group
from groupmatch.features import extract_image
from groupmatch.features.disk import DISK
from groupmatch.images import read_image
from groupmatch.matching import LightGlueMatcher
from groupmatch.models.comatcher import CoMatcher, group_inputs, load_comatcher
from groupmatch.models.lightglue import LightGlue, pad_features

SCENE = Path(__file__).parents[1].parent / "shared" / "datasets" / "fountain-P11"
NO_ADAPT = {"depth_confidence": -1, "width_confidence": -1}


def extract(indices: list[int], n: int) -> list[dict]:
    """DISK features of the scene's images at 1024 px (keypoints in original pixels)."""
    extractor = DISK({"max_keypoints": n}, device="cpu")
    return [
        extract_image(extractor, read_image(SCENE / "images" / f"{k:04d}.jpg"), 1024)
        for k in indices
    ]


def top(f: dict, n: int) -> dict:
    keep = np.sort(np.argsort(-f["scores"], kind="stable")[:n])
    return {**f, "keypoints": f["keypoints"][keep], "descriptors": f["descriptors"][keep]}


def parse_layers(spec: str, n_layers: int) -> list[int]:
    """``"0-2"``, ``"0,4,8"`` or ``"all"`` -> layer indices."""
    if spec == "all":
        return list(range(n_layers))
    layers = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        layers += range(int(lo), int(hi or lo) + 1)
    if not layers or min(layers) < 0 or max(layers) >= n_layers:
        raise SystemExit(f"--gate-layers {spec!r}: layers must lie in 0-{n_layers - 1}")
    return layers


def keep_layers(model: CoMatcher, layers: list[int]) -> CoMatcher:
    """A copy of ``model`` with Source/Target Cross only in ``layers`` (zero gates elsewhere)."""
    model = copy.deepcopy(model)
    with torch.no_grad():
        for i, blocks in enumerate(zip(model.source_cross, model.target_cross, strict=True)):
            if i not in layers:
                for block in blocks:
                    block.gate.zero_()
    return model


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
    parser.add_argument("--sources", type=int, nargs="*", default=[3, 4], help="values of M")
    parser.add_argument(
        "--weights",
        nargs="*",
        default=[],
        help="multi-view files: the first is the gated model (else random gates), the others go "
        "into the second table",
    )
    parser.add_argument("--gate-layers", nargs="*", default=[], help="layer sets, e.g. 0-8 6-8")
    parser.add_argument(
        "--source-window",
        type=int,
        default=0,
        help="the gated model's local Source Cross (K points per mate; a file's own wins)",
    )
    parser.add_argument(
        "--depth-confidence",
        type=float,
        default=None,
        help="the gated model's adaptive depth threshold [default: CoMatcher's, 0.95]",
    )
    parser.add_argument(
        "--skip-confident-pairs",
        type=float,
        nargs="*",
        default=[],
        help="second-table rows: the first --weights file with CoMatcher(skip_confident_pairs=V)",
    )
    args = parser.parse_args()
    if args.skip_confident_pairs and not args.weights:
        parser.error("--skip-confident-pairs needs --weights")
    torch.set_num_threads(args.threads)
    all_feats = extract([0, 1, 2, 3, 4], max(args.points))
    lightglue = LightGlue(NO_ADAPT).eval()
    adaptive_lg = LightGlue().eval()
    full = CoMatcher(NO_ADAPT).eval()
    untrained = CoMatcher().eval()
    uncorrelated = CoMatcher(correlation=False).eval()
    depth = {} if args.depth_confidence is None else {"depth_confidence": args.depth_confidence}
    if args.weights:
        first = args.weights[0]
        gated = load_comatcher(mv_weights=first, source_window=args.source_window, **depth)
    else:
        gated = CoMatcher(source_window=args.source_window, **depth).eval()
        torch.manual_seed(0)
        with torch.no_grad():
            for block in (*gated.source_cross, *gated.target_cross):
                block.gate.copy_(0.2 * torch.rand_like(block.gate))
    n_layers = len(gated.source_cross)
    subsets = {
        f"layers {spec}": keep_layers(gated, parse_layers(spec, n_layers))
        for spec in args.gate_layers
    }
    for path in args.weights[1:]:
        subsets[path] = load_comatcher(mv_weights=path, **depth)
    for value in args.skip_confident_pairs:
        subsets[f"{args.weights[0]}, skip_confident_pairs {value}"] = load_comatcher(
            mv_weights=args.weights[0], skip_confident_pairs=value, **depth
        )
    pair_matcher = LightGlueMatcher({"batch_size": 8}, device="cpu")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {args.repeats} repeats")
    windows = sorted({int(b.window) for b in gated.source_cross if bool(b.gate.any())})
    gates = args.weights[0] if args.weights else "random gates in [0, 0.2)"
    print(f"gated model: {gates}, Source Cross windows (of the blocks that act) {windows}")
    subset_rows = []
    print(
        "| points | M | LightGlue full ms/pair | LightGlue adaptive ms/pair (stop) | "
        "CoMatcher full ms/pair | ratio | CoMatcher adaptive ms/pair (stop) | ratio | "
        "CoMatcher no correlation ms/pair | ratio | CoMatcher gated ms/pair (stop) | ratio |"
    )
    print("|" + "---|" * 12)
    for n in args.points:
        feats = [top(f, n) for f in all_feats]
        for m in args.sources:
            sources, target = feats[:m], feats[4]
            tracks, _ = connect_group(sources, pair_matcher)
            group = group_inputs(target, sources, tracks)
            singles = [pair_inputs([(s, target)]) for s in sources]
            runs = {
                "lg_full": lambda singles=singles: [lightglue(d) for d in singles],
                "lg_adaptive": lambda singles=singles: [adaptive_lg(d) for d in singles],
                "full": lambda group=group: [full(group)],
                "adaptive": lambda group=group: [untrained(group)],
                "no_correlation": lambda group=group: [uncorrelated(group)],
                "gated": lambda group=group: [gated(group)],
                **{
                    label: lambda group=group, model=model: [model(group)]
                    for label, model in subsets.items()
                },
            }
            times = {k: [] for k in runs}
            stops = {}
            with torch.inference_mode():
                for key, fn in runs.items():  # warm-up; mean layers per pair
                    outs = fn()
                    stops[key] = statistics.mean(
                        float(x) for o in outs for x in o.get("stops", [o["stop"]])
                    )
                for _ in range(args.repeats):
                    for key, fn in runs.items():
                        start = time.perf_counter()
                        fn()
                        times[key].append(time.perf_counter() - start)
            ms = {k: 1e3 * statistics.median(v) / m for k, v in times.items()}
            base = ms["lg_adaptive"]
            cells = [f"{ms['lg_full']:.0f}", f"{base:.0f} ({stops['lg_adaptive']:.1f})"]
            for key in ("full", "adaptive", "no_correlation", "gated"):
                stop = "" if key in ("full", "no_correlation") else f" ({stops[key]:.1f})"
                cells += [f"{ms[key]:.0f}{stop}", f"{ms[key] / base:.2f}x"]
            print(f"| {n} | {m} | " + " | ".join(cells) + " |", flush=True)
            for key in subsets:
                subset_rows.append(
                    f"| {n} | {m} | {key} | {base:.0f} | {ms[key]:.0f} ({stops[key]:.1f}) | "
                    f"{ms[key] / base:.2f}x |"
                )
    if subset_rows:
        print(
            "\n| points | M | model (blocks kept, or a file) | LightGlue adaptive ms/pair | "
            "CoMatcher ms/pair (stop) | ratio |"
        )
        print("|" + "---|" * 6)
        print("\n".join(subset_rows))


if __name__ == "__main__":
    main()
