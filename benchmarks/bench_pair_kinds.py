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

With ``--pass-sets`` the pass pairs' matches are also made of both runs' (:func:`combined`):
only the default's that LightGlue has too, and the default's plus LightGlue's on keypoints the
default leaves free; where in the pass matches a difference lies. With ``--drop SHARE --draws
K`` a control row: LightGlue's run with SHARE of its pass-pair matches dropped at random, K
draws (AUC@5 per draw in the last column): how far the mapping moves when a few matches of those
pairs go and nothing else changes. With ``--rematch CONF ...`` (JSON objects of LightGlue
options) a control row each: LightGlue's run with its pass pairs matched again by LightGlue
with those options (``{"depth_confidence": -1}``: every layer); pairwise matches as good that
differ at the margin, and what that alone does to the mapping (``{}`` gives LightGlue's own).

    .venv/bin/python benchmarks/bench_pair_kinds.py --work out/bench --scenes kangaroo-all \\
        --default disk_comatcher --lightglue disk_lightglue --seeds 0 1 2
    .venv/bin/python benchmarks/bench_pair_kinds.py --work out/bench --scenes Herz-Jesus-P8 \\
        --default disk_comatcher_real-d95 --pass-sets --drop 0.02 --draws 10 \\
        --rematch '{}' '{"depth_confidence": -1}' '{"width_confidence": -1}'
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
from bench_collections import how_matched
from bench_sfm_seeds import scene_folder, seed_metrics

from groupmatch.colmap_db import verified_pairs
from groupmatch.io import (
    find_pair,
    names_to_pair,
    read_features,
    read_matches_of_pairs,
    write_matches,
)
from groupmatch.matching import indices_to_matches0
from groupmatch.models.lightglue import load_lightglue, match_pairs_batched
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
    # and what gives its pairs' order and directions (pipeline.run_pairs)
    for name in (
        "config.yaml",
        "images.txt",
        "features.h5",
        "pairs.txt",
        "groups.json",
        "overlap.npy",
    ):
        if (run / name).exists():
            (out / name).symlink_to((run / name).resolve())
    shutil.copyfile(run / "matches.h5", out / "matches.h5")
    return out


def swapped_run(default: Path, lightglue: Path, pairs: list[tuple[str, str]], tmp: Path) -> Path:
    """A run folder in ``tmp`` that is ``default`` with the matches of ``pairs`` replaced by
    ``lightglue``'s."""
    found = read_matches_of_pairs(lightglue / "matches.h5", pairs)
    return rewritten_run(default, dict(zip(pairs, found, strict=True)), tmp)


def combined(ours: tuple, theirs: tuple, rule: str) -> tuple[np.ndarray, np.ndarray]:
    """One pair's matches from two runs' ((K, 2) indices, (K,) scores), as (indices, scores):
    "shared" keeps ours that theirs has too; "added" is ours plus each of theirs whose two
    keypoints ours leaves unmatched (still one-to-one)."""
    (idx, scores), (other, other_scores) = ours, theirs
    if rule == "shared":
        theirs_set = set(map(tuple, other))
        keep = np.array([tuple(m) in theirs_set for m in idx], bool)
        return idx[keep], scores[keep]
    if rule == "added":
        used0, used1 = set(idx[:, 0]), set(idx[:, 1])
        free = np.array([i not in used0 and j not in used1 for i, j in other], bool)
        return (
            np.concatenate([idx, other[free]]).reshape(-1, 2),
            np.concatenate([scores, other_scores[free]]),
        )
    raise ValueError(f"unknown rule {rule!r}: shared or added")


def dropped(idx: np.ndarray, scores: np.ndarray, share: float, rng: np.random.Generator):
    """(indices, scores) with ``round(share * K)`` of the K matches left out at random."""
    keep = np.sort(rng.permutation(len(idx))[int(round(share * len(idx))) :])
    return idx[keep], scores[keep]


def rewritten_run(run: Path, matches: dict, tmp: Path) -> Path:
    """A run folder in ``tmp`` that is ``run`` with the pairs of ``matches`` ({(a, b): (K, 2)
    indices into a and b, (K,) scores}) stored anew, each with its stored context."""
    out = run_copy(run, tmp)
    with h5py.File(run / "features.h5") as feats, h5py.File(out / "matches.h5", "a") as fd:
        for (a, b), (idx, scores) in matches.items():
            key, _ = find_pair(fd, a, b)
            context = fd[key].attrs.get("context")
            del fd[key]
            n0 = feats[a]["keypoints"].shape[0]
            write_matches(fd, a, b, *indices_to_matches0(idx, scores, n0), context)
    return out


def rematched(run: Path, pairs: list[tuple[str, str]], conf: dict) -> dict:
    """{(a, b): (indices, scores)} of ``pairs`` matched again by LightGlue (DISK weights,
    the CPU) with ``conf`` over its defaults, from the run's features."""
    model = load_lightglue(None, "cpu", **conf)
    names = {n for p in pairs for n in p}
    feats = {n: read_features(run / "features.h5", n) for n in names}
    found = match_pairs_batched(model, [(feats[a], feats[b]) for a, b in pairs])
    return dict(zip(pairs, found, strict=True))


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
    parser.add_argument("--pass-sets", action="store_true", help="rows of both runs' pass matches")
    parser.add_argument("--drop", type=float, help="the control: share of LightGlue's pass matches")
    parser.add_argument("--draws", type=int, default=10, help="random draws of --drop")
    parser.add_argument(
        "--rematch", nargs="*", type=json.loads, default=[], metavar="CONF",
        help="controls: LightGlue's pass pairs matched again with these LightGlue options",
    )  # fmt: skip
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
            our_passes = dict(
                zip(passes, read_matches_of_pairs(default / "matches.h5", passes), strict=True)
            )
            lightglue_passes = dict(
                zip(passes, read_matches_of_pairs(lightglue / "matches.h5", passes), strict=True)
            )
            if args.pass_sets and passes:
                for rule, label in (
                    ("shared", "the default's, pass matches only those LightGlue has too"),
                    ("added", "the default's, pass matches plus LightGlue's on free keypoints"),
                ):
                    sets = {p: combined(our_passes[p], lightglue_passes[p], rule) for p in passes}
                    sub = Path(tmp) / rule
                    sub.mkdir()
                    rows.insert(-1, (label, rewritten_run(default, sets, sub)))
            for label, run in rows:
                m = mean_metrics(run, folder, args.seeds)
                results.append({"scene": scene, "matches": label, **m})
                print(f"| {label} | {metric_cells(m, rotation=True)} |", flush=True)
            for k, conf in enumerate(args.rematch if passes else []):
                sub = Path(tmp) / f"rematch{k}"
                sub.mkdir()
                run = rewritten_run(lightglue, rematched(lightglue, passes, conf), sub)
                m = mean_metrics(run, folder, args.seeds)
                label = f"LightGlue's, pass pairs matched again with {json.dumps(conf)}"
                results.append({"scene": scene, "matches": label, **m})
                print(f"| {label} | {metric_cells(m, rotation=True)} |", flush=True)
            if args.drop and passes:
                draws = []
                for k in range(args.draws):
                    rng = np.random.default_rng(k)
                    sets = {p: dropped(*lightglue_passes[p], args.drop, rng) for p in passes}
                    sub = Path(tmp) / f"drop{k}"
                    sub.mkdir()
                    draws.append(
                        mean_metrics(rewritten_run(lightglue, sets, sub), folder, args.seeds)
                    )
                m = {
                    k: float(np.mean([d[k] for d in draws]))
                    for k in draws[0]
                    if k != "auc5_per_seed"
                }
                m |= {"total": draws[0]["total"], "auc5_per_seed": [d["auc5"] for d in draws]}
                label = (
                    f"LightGlue's, {args.drop:.0%} of its pass matches dropped at random "
                    f"({args.draws} draws, AUC@5 sd {np.std(m['auc5_per_seed'], ddof=1):.2f})"
                )
                results.append({"scene": scene, "matches": label, **m})
                print(f"| {label} | {metric_cells(m, rotation=True)} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
