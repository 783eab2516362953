"""The CoMatcher passes' own settings alone: a finished groupwise run's passes matched again
with each score threshold or matcher variant, the rest of its matches kept, verified and mapped
with each seed.

The passes are the run's own (``matches.h5`` records each pass pair's group, sources and
target), so a row is what a run whose passes used that ``filter_threshold`` (or
``target_cross``, ``correlation``) would give, its pairwise and intra-group pairs (LightGlue at
the run's threshold) unchanged: grouping and tracks do not depend on the passes. Why: version
3's passes give 1-4% fewer matches than LightGlue at the same 0.1 on pairs that need no help
(Herz-Jesus-P8, kangaroo-all), as if its scores were a little lower throughout.

    .venv/bin/python benchmarks/bench_pass_threshold.py --work out/bench \\
        --scenes kangaroo-all milk-all --run disk_comatcher --thresholds 0.05 0.07 --seeds 0 1 2
    .venv/bin/python benchmarks/bench_pass_threshold.py ... --thresholds \\
        --variants '{"target_cross": false}'

A variant's keys are ``MatcherConfig`` fields or, else, ``CoMatcher`` options (an ablation such
as ``{"depth_confidence": -1}``); ``--matches-only`` counts the pass matches without mapping.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import fields, replace
from pathlib import Path

import h5py
import numpy as np
import torch
from bench_pair_kinds import mean_metrics, metric_cells, run_copy
from bench_sfm_seeds import scene_folder

from groupmatch.config import MatcherConfig, load_config, save_config
from groupmatch.io import pair_contexts, read_features, write_matches
from groupmatch.models.comatcher import match_group_matches0
from groupmatch.pipeline import make_comatcher
from groupmatch.tracks import read_tracks, track_group_members

ROOT = Path(__file__).resolve().parents[1]


def run_passes(run: Path) -> list[dict]:
    """The passes of ``run``: their contexts (group, sources, target) as stored."""
    contexts = {c for c in pair_contexts(run / "matches.h5").values() if c and "sources" in c}
    return [json.loads(c) | {"context": c} for c in sorted(contexts)]


def rematched_run(run: Path, variant: dict, tmp: Path) -> tuple[Path, int]:
    """A run folder in ``tmp``: ``run`` with every pass matched again with ``variant``
    (``MatcherConfig`` fields, the other keys ``CoMatcher`` options); and the number of pass
    matches it holds."""
    out = run_copy(run, tmp)
    config = load_config(run / "config.yaml")
    settings = {f.name for f in fields(MatcherConfig)}
    matcher = {k: v for k, v in variant.items() if k in settings}
    config = replace(config, matcher=replace(config.matcher, **matcher))
    (out / "config.yaml").unlink()
    save_config(config, out / "config.yaml")  # remap keeps the matches scoring filter_threshold
    model = make_comatcher(config, **{k: v for k, v in variant.items() if k not in settings})
    groups = {tuple(m): k for k, m in track_group_members(run / "tracks.h5").items()}
    features = run / "features.h5"
    kept = 0
    with h5py.File(out / "matches.h5", "a") as fd:
        for p in run_passes(run):
            members, ids = read_tracks(run / "tracks.h5", groups[tuple(p["group"])])
            track_of = dict(zip(members, ids, strict=True))
            with torch.inference_mode():
                result = match_group_matches0(
                    model,
                    read_features(features, p["target"]),
                    [read_features(features, s) for s in p["sources"]],
                    [track_of[s] for s in p["sources"]],
                )
            for source, (m0, s0) in zip(p["sources"], result, strict=True):
                write_matches(fd, source, p["target"], m0, s0, p["context"])
                kept += int((m0 >= 0).sum())
    return out, kept


def pass_matches(run: Path) -> int:
    """The matches ``run``'s passes hold."""
    total = 0
    with h5py.File(run / "matches.h5") as fd:
        for key, context in pair_contexts(run / "matches.h5").items():
            if context and "sources" in context:
                total += int((np.asarray(fd[key]["matches0"]) >= 0).sum())
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench")
    parser.add_argument("--scenes", nargs="+", default=["kangaroo-all", "milk-all"])
    parser.add_argument("--run", default="disk_comatcher", help="the groupwise run's folder")
    parser.add_argument("--thresholds", nargs="*", type=float, default=[0.05, 0.07])
    parser.add_argument(
        "--variants", nargs="*", type=json.loads, default=[],
        help='matcher settings (JSON) for the passes, e.g. \'{"target_cross": false}\'',
    )  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--matches-only", action="store_true", help="count the pass matches, map nothing"
    )
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    results = []
    print("| scene | passes matched with | passes | pass matches | registered | points | AUC@5 "
          "| AUC@10 | AUC@5 per seed |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        run = args.work / "runs" / scene / args.run
        if not (run / "summary.json").is_file():
            raise SystemExit(f"{run}: no finished run (bench_reconstruct.py first)")
        folder = scene_folder(args.work, scene)
        own = load_config(run / "config.yaml").matcher.filter_threshold
        rows = [(f"{own:g} (the run's)", run, pass_matches(run))]
        variants = [({"filter_threshold": t}, f"{t:g}") for t in args.thresholds]
        variants += [(v, json.dumps(v)) for v in args.variants]
        passes = len(run_passes(run))
        with tempfile.TemporaryDirectory() as tmp:
            for k, (variant, label) in enumerate(variants):
                sub = Path(tmp) / str(k)
                sub.mkdir()
                rows.append((label, *rematched_run(run, variant, sub)))
            for label, folder_run, matches in rows:
                if args.matches_only:
                    results.append({"scene": scene, "passes": label, "pass_matches": matches})
                    print(f"| {scene} | {label} | {passes} | {matches} | | | | | |", flush=True)
                    continue
                m = mean_metrics(folder_run, folder, args.seeds)
                results.append({"scene": scene, "passes": label, "pass_matches": matches, **m})
                row = f"| {scene} | {label} | {passes} | {matches} | {metric_cells(m)} |"
                print(row, flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
