"""End-to-end benchmark: groupmatch's matchers against COLMAP's own SIFT pipeline.

For every scene (the shared real scenes with their true intrinsics, and synthetic scenes) it runs
``reconstruct`` with each method, evaluates against the ground truth, and prints a Markdown table:
registered images, 3D points, mean track length, rotation error, AUC@5/10 and wall time per stage.

    .venv/bin/python benchmarks/bench_reconstruct.py                      # everything
    .venv/bin/python benchmarks/bench_reconstruct.py --scenes fountain-P11 --methods colmap sift+nn

Methods: ``colmap`` (pycolmap extract_features + match_exhaustive + incremental_mapping) and
``FEATURES+MATCHER`` for groupmatch (e.g. ``sift+nn``, ``disk+nn``, ``disk+lightglue``,
``disk+comatcher``), with ``@NORM`` for the grouping's score norm (``disk+comatcher@degree``;
default ``group``). All runs use the same known camera and seed. ``--weights FILE`` gives the
CoMatcher runs a multi-view file (``reconstruct --weights``); ``--suffix`` names their folders
apart (``disk_comatcher_SUFFIX``), e.g. ``--methods disk+comatcher --reuse-features --weights
out/training/v2/run_late/comatcher_mv_best.pt --suffix v2``; ``--weights untrained`` gives zero
gates, ``--correlation`` / ``--no-correlation`` turn the multi-view correlation on or off,
``--target-cross`` / ``--no-target-cross`` the Target Cross blocks, ``--rematch-below N``
matches pass pairs left with fewer than N matches again with LightGlue (``matcher.rematch_below``),
``--pass-min-overlap X`` leaves pairs the overlap estimate gives less than X out of the passes
(``matcher.pass_min_overlap``, 0.1 by default; 0 puts every pair in passes), and
``--pass-max-overlap X`` those it gives more than X (``matcher.pass_max_overlap``, 0.4 by
default; 1: off).
``kangaroo-wide`` and ``milk-wide`` are wide-baseline subsets of the real validation sets,
``kangaroo-all`` and ``milk-all`` the whole sets (tuning data: dense captures, as a collection).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import pycolmap

from groupmatch.config import load_config
from groupmatch.evaluate import evaluate
from groupmatch.mapping import mapper_options
from groupmatch.pipeline import reconstruct, start_from_features
from groupmatch.synthetic import synthesize

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
REAL_SCENES = ("fountain-P11", "Herz-Jesus-P8", "templeRing")
# name -> (preset, images, seed, degrees between neighbouring views; None: 10)
SYNTH_SCENES = {
    "synth-occluded": ("occluded", 30, 0, None),
    "synth-repetitive": ("repetitive", 30, 0, None),
    # wide baselines: 24 views 25 degrees apart, on two rings
    "synth-occluded-wide": ("occluded", 24, 11, 25.0),
    "synth-repetitive-wide": ("repetitive", 24, 11, 25.0),
}
# Scenes for choosing settings (not run by default): other renders of the same presets, and
# wide-baseline subsets of the real validation sets (../shared/datasets/real: name -> set), every
# view 20-40 degrees from its nearest (reference.wide_baseline_subset), at most 16.
TUNE_SCENES = {"synth-occluded-seed1": ("occluded", 30, 1, None)}
REAL_WIDE_SCENES = {"kangaroo-wide": "kangaroo", "milk-wide": "milk"}
REAL_ALL_SCENES = {"kangaroo-all": "kangaroo", "milk-all": "milk"}
RENDERED_SCENES = {**SYNTH_SCENES, **TUNE_SCENES, **REAL_WIDE_SCENES}


def real_wide_subset(name: str, work: Path) -> Path:
    """The folder of a wide-baseline subset of a real set: ``images/`` (links) and ``gt/``
    (the set's cameras.txt, its images.txt lines of the chosen views, no points)."""
    from groupmatch.reference import load_gt, wide_baseline_subset

    src, out = DATASETS / "real" / REAL_WIDE_SCENES[name], work / name
    if (out / "gt" / "images.txt").is_file():
        return out
    names = sorted(p.name for p in (src / "images").iterdir())
    _, R, _ = load_gt(src / "gt", names)
    keep = {names[k] for k in wide_baseline_subset(R)}
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "gt").mkdir(exist_ok=True)
    for n in sorted(keep):
        link = out / "images" / n
        if not link.exists():
            link.symlink_to((src / "images" / n).resolve())
    # two lines per image, a pose and its (possibly empty) points
    lines = [ln for ln in (src / "gt" / "images.txt").read_text().splitlines() if ln[:1] != "#"]
    kept, k = [], 0
    while k < len(lines):
        if lines[k].strip():
            if " ".join(lines[k].split()[9:]) in keep:
                kept += [lines[k], lines[k + 1] if k + 1 < len(lines) else ""]
            k += 2
        else:
            k += 1
    shutil.copyfile(src / "gt" / "cameras.txt", out / "gt" / "cameras.txt")
    (out / "gt" / "points3D.txt").write_text("")
    (out / "gt" / "images.txt").write_text("\n".join(kept) + "\n")
    return out


def known_camera(gt_dir: Path) -> tuple[str | None, str | None]:
    """The camera all images of the ground truth share, as (model, params); (None, None) when
    they differ (templeRing's two principal points): then every method estimates the
    intrinsics. A ground truth may list the shared camera once or once per image."""
    rec = pycolmap.Reconstruction(str(gt_dir))
    cameras = {
        (cam.model.name, cam.width, cam.height, ",".join(f"{p:.6f}" for p in cam.params))
        for cam in rec.cameras.values()
    }
    if len(cameras) != 1:
        return None, None
    model, _, _, params = cameras.pop()
    return model, params


def scene_dirs(name: str, work: Path) -> tuple[Path, Path]:
    if name in REAL_WIDE_SCENES:
        out = real_wide_subset(name, work)
        return out / "images", out / "gt"
    if name in REAL_ALL_SCENES:
        src = DATASETS / "real" / REAL_ALL_SCENES[name]
        return src / "images", src / "gt"
    if name in RENDERED_SCENES:
        preset, n, seed, spacing = RENDERED_SCENES[name]
        out = work / name
        if not (out / "gt").is_dir():
            synthesize(out, num_images=n, seed=seed, preset=preset, spacing=spacing)
        return out / "images", out / "gt"
    return DATASETS / name / "images", DATASETS / name / "gt"


def run_colmap(images: Path, gt: Path, out: Path, max_side: int) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    model, params = known_camera(gt)
    reader = pycolmap.ImageReaderOptions()
    if model is not None:
        reader.camera_model = model
        reader.camera_params = params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_side
    timings = {}
    t = time.perf_counter()
    pycolmap.extract_features(
        out / "database.db",
        images,
        camera_mode=pycolmap.CameraMode.SINGLE if model else pycolmap.CameraMode.AUTO,
        reader_options=reader,
        extraction_options=extraction,
    )
    timings["features"] = time.perf_counter() - t
    t = time.perf_counter()
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    pycolmap.match_exhaustive(out / "database.db", verification_options=verification)
    timings["matching"] = time.perf_counter() - t  # extraction-free: matching + verification
    t = time.perf_counter()
    n = len(list(images.iterdir()))
    models = pycolmap.incremental_mapping(
        out / "database.db",
        images,
        out / "sparse",
        mapper_options(n, 0, fix_intrinsics=model is not None),
    )
    timings["mapping"] = time.perf_counter() - t
    best = max(models, key=lambda k: models[k].num_reg_images())
    pairs = n * (n - 1) // 2
    return {
        "model": out / "sparse" / str(best),
        "timings": timings,
        "pairs": pairs,
        "ms_per_pair": 1000 * timings["matching"] / pairs,
    }


def run_groupmatch(
    images: Path,
    gt: Path,
    out: Path,
    method: str,
    max_side: int,
    max_keypoints: int | None,
    features_from: Path | None,
    weights: Path | None = None,
    correlation: bool | None = None,
    target_cross: bool | None = None,
    rematch_below: int | None = None,
    pass_min_overlap: float | None = None,
    pass_max_overlap: float | None = None,
) -> dict:
    features, matcher = method.split("+")
    matcher, _, score_norm = matcher.partition("@")
    model, params = known_camera(gt)
    config = load_config(
        None,
        {
            "features": {"type": features, "resize_max": max_side, "max_keypoints": max_keypoints},
            "matcher": {
                "type": matcher,
                "weights": str(weights) if weights else None,
                **({} if correlation is None else {"correlation": correlation}),
                **({} if target_cross is None else {"target_cross": target_cross}),
                **({} if rematch_below is None else {"rematch_below": rematch_below}),
                **({} if pass_min_overlap is None else {"pass_min_overlap": pass_min_overlap}),
                **({} if pass_max_overlap is None else {"pass_max_overlap": pass_max_overlap}),
            },
            "camera": {"model": model, "params": params},
            "grouping": {"score_norm": score_norm or "group"},
        },
    )
    source = features_from if features_from is not None and features_from.exists() else None
    if source is not None and out in source.parents:  # this method's own earlier run: set aside
        source = out.with_name(out.name + ".features.h5")
        os.replace(features_from, source)
    shutil.rmtree(out, ignore_errors=True)
    if source is not None:  # the features of an earlier run, copied once
        start_from_features(out, source, config)
        if source != features_from:
            source.unlink()
    summary = reconstruct(images, out, config, progress=False)
    cpu_times = summary.get("cpu_timings") or {}  # none of an older run, or under Ray
    parts = [cpu_times.get(s) for s in ("matching", "connecting") if s in summary["timings"]]
    cpu = sum(parts) if parts and None not in parts else None
    return {
        "model": out / "sparse" / "0",
        "timings": summary["timings"],
        "pairs": summary["pairs"],
        "groups": summary.get("groups"),
        # connecting matches the intra-group pairs, matching the others: both are matching time
        "ms_per_pair": 1000
        * (summary["timings"].get("matching", 0) + summary["timings"].get("connecting", 0))
        / max(summary["pairs"], 1),
        # the same from CPU time, which a host that takes the CPU away does not lengthen
        "cpu_ms_per_pair": 1000 * cpu / max(summary["pairs"], 1) if cpu is not None else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=[*REAL_SCENES, *SYNTH_SCENES])
    parser.add_argument("--methods", nargs="+", default=["colmap", "sift+nn", "disk+nn"])
    parser.add_argument("--max-side", type=int, default=1600)
    parser.add_argument("--max-keypoints", type=int, default=None, help="default: per extractor")
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench")
    parser.add_argument("--json", type=Path, help="Also write the rows as JSON here.")
    parser.add_argument(
        "--reuse-features",
        action="store_true",
        help="Start from the features of an earlier run of this script (same settings!).",
    )
    parser.add_argument("--weights", type=Path, help="multi-view file for the CoMatcher methods")
    parser.add_argument("--suffix", help="appended to the CoMatcher methods' folder names")
    parser.add_argument(
        "--correlation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="CoMatcher's multi-view correlation on or off (default: the pipeline's)",
    )
    parser.add_argument(
        "--target-cross",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="CoMatcher's Target Cross on or off (default: the pipeline's)",
    )
    parser.add_argument(
        "--rematch-below",
        type=int,
        help="matcher.rematch_below: pass pairs with fewer matches go to LightGlue too",
    )
    parser.add_argument(
        "--pass-min-overlap",
        type=float,
        help="matcher.pass_min_overlap (0.1; 0: off): pairs estimated lower go to LightGlue",
    )
    parser.add_argument(
        "--pass-max-overlap",
        type=float,
        help="matcher.pass_max_overlap (0.4; 1: off): pairs estimated higher go to LightGlue",
    )
    args = parser.parse_args()

    rows = []
    header = (
        "| scene | method | registered | 3D points | track length | rot. err. median (deg) "
        "| AUC@5 | AUC@10 | matching ms/pair (CPU) | time per stage (s) |"
    )
    print(header)
    print("|" + "---|" * 10)
    for scene in args.scenes:
        images, gt = scene_dirs(scene, args.work)
        features_of: dict[str, Path] = {}
        if args.reuse_features:
            for old in sorted((args.work / "runs" / scene).glob("*_*/features.h5")):
                features_of.setdefault(old.parent.name.split("_")[0], old)
        for method in args.methods:
            out = args.work / "runs" / scene / method.replace("+", "_").replace("@", "-")
            comatcher = "+comatcher" in method
            if comatcher and args.suffix:
                out = out.with_name(f"{out.name}_{args.suffix}")
            start = time.perf_counter()
            if method == "colmap":
                result = run_colmap(images, gt, out, args.max_side)
            else:
                kind = method.split("+")[0]
                result = run_groupmatch(
                    images,
                    gt,
                    out,
                    method,
                    args.max_side,
                    args.max_keypoints,
                    features_of.get(kind),
                    args.weights if comatcher else None,
                    args.correlation,
                    args.target_cross,
                    args.rematch_below,
                    args.pass_min_overlap,
                    args.pass_max_overlap,
                )
                features_of.setdefault(kind, out / "features.h5")
            wall = time.perf_counter() - start
            metrics = evaluate(result["model"], gt)
            stages = ", ".join(f"{k} {v:.1f}" for k, v in result["timings"].items())
            row = {"scene": scene, "method": method, "wall": wall, **metrics, **result}
            row["model"] = str(row["model"])
            rows.append(row)
            label = method + (f" ({result['groups']} groups)" if result.get("groups") else "")
            print(
                f"| {scene} | {label} | {metrics['registered']}/{metrics['total']} "
                f"| {metrics['num_points3D']} | {metrics['mean_track_length']:.2f} "
                f"| {metrics['rot_err_median_deg']:.3f} | {metrics['auc5']:.1f} "
                f"| {metrics['auc10']:.1f} | {result.get('ms_per_pair', float('nan')):.0f} "
                f"({result.get('cpu_ms_per_pair') or float('nan'):.0f}) "
                f"| {stages} (total {wall:.0f}) |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))


if __name__ == "__main__":
    main()
