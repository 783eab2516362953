"""Which of the default's pairs cost it against LightGlue: its matches with one kind of pair
swapped for LightGlue's, verified and mapped again with each seed.

For each scene, two finished runs of bench_reconstruct.py on the same features and pairs (the
default's folder and LightGlue's, under ``WORK/runs/<scene>/``) are compared by how the default
matched each pair (``bench_collections.how_matched``: "in a group" for connecting's LightGlue
with its verification, "pass of k" for a CoMatcher pass, "pairwise"). Per kind it prints the
pairs, how many each run's database verifies (15+ inliers) and their inliers; then the AUC of
the default's matches, of the default's with the pass pairs taken from LightGlue's run (all of
them, then only those the default verifies 5% fewer or 5% more inliers of than LightGlue), with
the intra-group pairs taken from it, and of LightGlue's own, each verified and mapped with every
seed (``bench_match_threshold.remap``, at each run's score threshold). Nothing is matched again.
With ``--estimated-above T ...`` also the pass pairs to which the overlap estimate gives T or
more (either way) are taken from LightGlue's, one row per T: what a gate above would do, short of
the passes' other pairs losing those sources from their context.

    .venv/bin/python benchmarks/bench_pair_kinds.py --work out/bench --scenes kangaroo-all \\
        --default disk_comatcher --lightglue disk_lightglue --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import h5py
from bench_collections import how_matched
from bench_sfm_seeds import scene_folder, seed_metrics

from groupmatch.colmap_db import verified_pairs
from groupmatch.io import find_pair, names_to_pair
from groupmatch.pipeline import pair_estimates

ROOT = Path(__file__).resolve().parents[1]


def kind_of(kind: str) -> str:
    """A pair's kind with the pass size dropped ("pass of 3" -> "pass")."""
    return "pass" if kind.startswith("pass") else kind


def run_copy(run: Path, tmp: Path) -> Path:
    """``tmp/run``: what remapping reads of ``run``, linked, with a copy of its matches.h5 to
    change."""
    out = tmp / "run"
    out.mkdir()
    for name in ("config.yaml", "images.txt", "features.h5"):
        (out / name).symlink_to((run / name).resolve())
    shutil.copyfile(run / "matches.h5", out / "matches.h5")
    return out


def swapped_run(default: Path, lightglue: Path, pairs: list[tuple[str, str]], tmp: Path) -> Path:
    """A run folder in ``tmp`` that is ``default`` with the matches of ``pairs`` replaced by
    ``lightglue``'s (stored as LightGlue stored them)."""
    run = run_copy(default, tmp)
    with h5py.File(run / "matches.h5", "a") as out, h5py.File(lightglue / "matches.h5") as src:
        for a, b in pairs:
            found = find_pair(out, a, b)
            if found is not None:
                del out[found[0]]
            key, _ = find_pair(src, a, b)
            src.copy(src[key], out, name=key)  # its own order: readers take either
    return run


def mean_metrics(run: Path, scene: Path, seeds: list[int]) -> dict:
    mean, metrics = seed_metrics(run, scene, seeds)
    return {**mean, "auc5_per_seed": [m["auc5"] for m in metrics], "total": metrics[0]["total"]}


def metric_cells(m: dict, rotation: bool = False) -> str:
    """The table cells of a :func:`mean_metrics` record: registered, points, (median rotation
    error,) AUC@5, AUC@10 and AUC@5 per seed."""
    rot = f" | {m['rot_err_median_deg']:.3f}" if rotation else ""
    return (
        f"{m['registered']:.1f}/{m['total']} | {m['num_points3D']:.0f}{rot} | {m['auc5']:.2f} "
        f"| {m['auc10']:.2f} | {' '.join(f'{v:.2f}' for v in m['auc5_per_seed'])}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench")
    parser.add_argument("--scenes", nargs="+", default=["kangaroo-all"])
    parser.add_argument("--default", default="disk_comatcher", help="the default's run folder")
    parser.add_argument("--lightglue", default="disk_lightglue", help="LightGlue's run folder")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--estimated-above", nargs="*", type=float, default=[], metavar="T")
    parser.add_argument(
        "--only-estimated",
        action="store_true",
        help="map only the two runs and the --estimated-above rows",
    )
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = []
    for scene in args.scenes:
        runs = args.work / "runs" / scene
        default, lightglue = runs / args.default, runs / args.lightglue
        for run in (default, lightglue):
            if not (run / "summary.json").is_file():
                raise SystemExit(f"{run}: no finished run (bench_reconstruct.py first)")
        kinds = {p: kind_of(k) for p, k in how_matched(default).items()}
        ours = verified_pairs(default / "database.db", 15)
        theirs = verified_pairs(lightglue / "database.db", 15)
        print(f"\n{scene}: the default's pairs by how it matched them, 15+ inliers verified")
        print("| kind | pairs | verified: default / LightGlue | inliers: default / LightGlue |")
        print("|---|---|---|---|")
        by_kind: dict[str, list] = {}
        for pair, kind in kinds.items():
            by_kind.setdefault(kind, []).append(pair)
        for kind, pairs in sorted(by_kind.items()):
            a, b = [sum(p in v for p in pairs) for v in (ours, theirs)]
            na, nb = [sum(v.get(p, 0) for p in pairs) for v in (ours, theirs)]
            print(f"| {kind} | {len(pairs)} | {a} / {b} | {na} / {nb} ({na / max(nb, 1):.3f}) |")
        folder = scene_folder(args.work, scene)
        rows = [("the default's matches", default), ("LightGlue's", lightglue)]
        print(f"\n{scene}: verified and mapped with seeds {args.seeds} (means)")
        print(
            "| matches | registered | points | rot. err. median (deg) | AUC@5 | AUC@10 "
            "| AUC@5 per seed |"
        )
        print("|---|---|---|---|---|---|---|")
        passes = by_kind.get("pass", [])
        fewer = [p for p in passes if ours.get(p, 0) < 0.95 * theirs.get(p, 0)]
        more = [p for p in passes if ours.get(p, 0) > 1.05 * theirs.get(p, 0)]
        swaps = [
            ("the default's, pass pairs from LightGlue", passes),
            (f"... only the {len(fewer)} it verifies 5%+ fewer inliers of", fewer),
            (f"... only the {len(more)} it verifies 5%+ more inliers of", more),
            ("the default's, intra-group pairs from LightGlue", by_kind.get("in a group", [])),
        ]
        if args.only_estimated:
            swaps = []
        estimate = pair_estimates(default) if args.estimated_above else {}
        for t in args.estimated_above:
            above = [p for p in passes if estimate[names_to_pair(*p)] >= t]
            swaps.append((f"... only the {len(above)} estimated {t:g}+", above))
        with tempfile.TemporaryDirectory() as tmp:
            for k, (label, pairs) in enumerate(swaps):
                if pairs:
                    sub = Path(tmp) / str(k)
                    sub.mkdir()
                    rows.insert(-1, (label, swapped_run(default, lightglue, pairs, sub)))
            for label, run in rows:
                m = mean_metrics(run, folder, args.seeds)
                results.append({"scene": scene, "matches": label, **m})
                print(f"| {label} | {metric_cells(m, rotation=True)} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
