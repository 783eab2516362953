"""Real collections end to end: the default, ``--matcher lightglue`` and COLMAP's SIFT pipeline.

The two real collections of ``../shared/datasets/real`` without usable poses:

- ``south-building``: 128 photos walked around a building with one camera (one size, no EXIF:
  the pipeline's cameras are estimated and shared, as a user would run it);
- ``statue-of-liberty``: 135 internet photos from many cameras, all stored at 683x1024 with their
  EXIF stripped, so every method gives each photo its own camera (``--camera-mode per-image``;
  COLMAP's ``PER_IMAGE``).

Settings a CPU user would choose: DISK at ``--resize-max 1024 --max-keypoints 1024`` (the photos
are stored at 1024 px at most). Methods (``--methods``):

- ``default``: ``groupmatch reconstruct`` as shipped (retrieval pairs, groups, CoMatcher);
- ``lightglue``: ``--matcher lightglue`` on the default's features (copied), hence the same
  pairs (``pairs.txt`` is checked to be the same);
- ``colmap``: pycolmap's SIFT extraction (its defaults, 8192 features, at most 1024 px), its
  matcher on the default's ``pairs.txt`` (the same pair budget) and incremental mapping with the
  pipeline's mapper options;
- ``ray``: the default once more from scratch with ``--executor ray`` (a local Ray instance):
  it must give the same model;
- ``variant``: the default on the default's features (copied) with ``--weights FILE`` (a
  multi-view file, e.g. a training candidate) and/or ``--pass-min-overlap X`` /
  ``--pass-max-overlap X``, named
  ``default_SUFFIX`` by ``--suffix`` (required), so candidates sit beside the shipped default;
- ``default-global``, ``lightglue-global``: that run's database mapped again with
  ``--mapper global`` (GLOMAP), the mapping step alone.

Per run: wall time, CPU time (which a shared host taking the CPU does not lengthen), pairs and
peak resident memory of every stage; registered images, points, mean track length, reprojection
error and models. Pose accuracy (AUC@5/10/20 of the relative poses, rotation error) is
against the collection's COLMAP reconstruction from every pair at 8192 SIFT features
(``out/real/<scene>/colmap``, ``benchmarks/build_real_reference.py``): pseudo ground truth, as
MegaDepth's, which favours COLMAP's own SIFT. That reference's model numbers
and peak memory (the log ``out/real/<scene>.mem.log``) are printed beside it, not its times: it
was built while other work shared the machine.

Each run's row is kept in ``--work/<scene>/<method>.json``; a rerun prints the kept rows and
runs only the missing ones (an interrupted ``reconstruct`` resumes where it stopped; its stage
times add up over the runs that computed them). A kept pipeline run that a rerun under today's
settings would redo in part (the pipeline's defaults changed since) is set aside with its row
as ``<method>.oldN`` and run again from its features (``kept_row``), and a ``-global`` row
whose run's database is newer than it is run again too.

With ``--seeds 0 1 2`` each pipeline run's matches are also verified and mapped again with
every seed (seed 0 gives the run's own model back), against the reference: a collection's
incremental mapping can part one way or another from one seed to the next, and one run each
does not say how much of a difference between two methods is theirs.

    .venv/bin/python benchmarks/bench_collections.py --scenes south-building statue-of-liberty
    .venv/bin/python benchmarks/bench_collections.py --scenes statue-of-liberty \\
        --methods default lightglue --seeds 0 1 2
    .venv/bin/python benchmarks/bench_collections.py --scenes south-building --methods ray
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
from bench_sfm_seeds import seed_metrics

from groupmatch.colmap_db import verified_pairs
from groupmatch.config import load_config
from groupmatch.evaluate import evaluate, model_covisibility, poses, vector_angle_deg
from groupmatch.grouping import read_names
from groupmatch.mapping import mapper_options, model_stats
from groupmatch.mapping import reconstruct as map_database
from groupmatch.pipeline import reconstruct, run_schedule, start_from_features
from groupmatch.reference import REFERENCE, read_reference
from groupmatch.stages import StageRecords, peak_memory_mb, reset_peak_memory, stage_settings

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "datasets" / "real"
CACHE = ROOT / "out" / "real"  # build_real_reference.py's references
PER_IMAGE = {"south-building": False, "statue-of-liberty": True}
METHODS = (
    "default", "lightglue", "colmap", "ray", "default-global", "lightglue-global", "variant",
)  # fmt: skip


def photo_names(scene: str, first: int | None) -> list[str]:
    names = sorted(p.name for p in (REAL / scene / "images").iterdir() if p.is_file())
    return names[:first] if first else names


def is_variant(method: str) -> bool:
    """Whether ``method`` names a run of ``--methods variant`` (``default_SUFFIX``)."""
    return method.startswith("default_")


def is_disk_database(method: str) -> bool:
    """Whether the method's run builds a DISK database (the pipeline's runs)."""
    return method in ("default", "lightglue", "ray") or is_variant(method)


def pipeline_config(scene: str, method: str, work: Path, args) -> object:
    image_list = None
    if args.first:  # a smoke run on the first photos
        image_list = work / "images.txt"
        image_list.write_text("\n".join(photo_names(scene, args.first)) + "\n")
    variant = {}
    if is_variant(method):  # the settings it was asked for
        if args.weights is not None:
            variant["weights"] = str(args.weights.resolve())
        for key in ("pass_min_overlap", "pass_max_overlap"):
            if getattr(args, key) is not None:
                variant[key] = getattr(args, key)
    return load_config(
        None,
        {
            "features": {"resize_max": args.resize_max, "max_keypoints": args.max_keypoints},
            "matcher": {"type": "lightglue" if method == "lightglue" else "comatcher", **variant},
            "camera": {"mode": "per_image" if PER_IMAGE[scene] else "auto"},
            "executor": {"type": "ray" if method == "ray" else "local"},
            "image_list": None if image_list is None else str(image_list.resolve()),
        },
    )


def kept_row(work: Path, method: str, config) -> tuple[dict | None, Path | None]:
    """The kept row of a pipeline method (None when there is none, or when a rerun of its run
    under ``config`` would redo a stage: the pipeline's defaults changed) and, in that case,
    the features file the new run may start from. Such a run and its row are set aside as
    ``METHOD.oldN`` (nothing is deleted)."""
    path, out = work / f"{method}.json", work / method
    if not path.is_file():
        return None, None
    records = StageRecords(out)  # the pipeline's own rule for what a rerun would redo
    if not records.exists():  # a run from before the records: nothing to compare with
        return json.loads(path.read_text()), None
    names = read_names(out / "images.txt") if (out / "images.txt").is_file() else None
    settings = stage_settings(config.to_dict(), names)
    found = records.first_stale(settings)
    if found is None:
        return json.loads(path.read_text()), None
    stage, why = found
    aside = set_aside(work, method)
    print(f"{out}: {stage}: {why}: set aside as {aside.name}, run again", file=sys.stderr)
    features = aside / "features.h5"  # kept unless the features themselves are stale
    return None, features if stage != "features" and features.is_file() else None


def kept_global_row(work: Path, method: str) -> dict | None:
    """The kept row of a ``-global`` method, unless the run whose database it mapped was made
    again since (then it is set aside as ``kept_row`` does)."""
    path, database = work / f"{method}.json", work / method.removesuffix("-global") / "database.db"
    if not path.is_file():
        return None
    if not database.is_file() or database.stat().st_mtime <= path.stat().st_mtime:
        return json.loads(path.read_text())
    aside = set_aside(work, method)
    print(
        f"{work / method}: {database} is newer: set aside as {aside.name}, run again",
        file=sys.stderr,
    )
    return None


def set_aside(work: Path, method: str) -> Path:
    """Move a method's run and row to the first free ``METHOD.oldN`` (the row's model path
    follows the run)."""
    path, out = work / f"{method}.json", work / method
    n = 1
    while (work / f"{method}.old{n}").exists() or (work / f"{method}.old{n}.json").exists():
        n += 1
    aside = work / f"{method}.old{n}"
    if out.exists():
        out.rename(aside)
    row = json.loads(path.read_text())
    if row.get("model") and Path(row["model"]).parents[1] == out:
        row["model"] = str(aside / Path(row["model"]).relative_to(out))
    (work / f"{aside.name}.json").write_text(json.dumps(row, indent=1))
    path.unlink()
    return aside


def run_pipeline(scene: str, method: str, work: Path, config, features: Path | None = None) -> dict:
    """One pipeline run under ``config`` (``pipeline_config``); ``features``: an earlier run's
    file to start from (else the default's for the methods compared with it)."""
    out = work / method
    from_default = method == "lightglue" or is_variant(method)
    if features is None and from_default:
        features = work / "default" / "features.h5"
    if features is not None and not (out / "config.yaml").is_file():
        start_from_features(out, features, config)
    start = time.perf_counter()
    summary = reconstruct(REAL / scene / "images", out, config, progress=False)
    row = {
        "wall": time.perf_counter() - start,  # this call's: a resumed run's is only its part
        "timings": summary["timings"],
        "cpu_timings": summary.get("cpu_timings"),  # none under Ray
        "peak_memory_mb": summary["peak_memory_mb"],
        "pairs": summary["pairs"],
        "groups": summary.get("groups"),
        "model": str(out / "sparse" / "0"),
        "num_models": summary["num_models"],
    }
    if from_default:
        row["same_pairs"] = _pairs(out) == _pairs(work / "default")
    return row


def cpu_timings(row: dict) -> dict | None:
    """The row's CPU seconds per stage; for a pipeline row kept before they were recorded, its
    run's ``summary.json`` (none where that run predates CPU times)."""
    if "cpu_timings" in row or not row.get("model"):
        return row.get("cpu_timings")
    summary = Path(row["model"]).parents[1] / "summary.json"
    if not summary.is_file():
        return None
    return json.loads(summary.read_text()).get("cpu_timings")


def total_time(row: dict) -> float:
    """The sum of the row's stage times (those of an interrupted and resumed run add up over
    its calls, where the row's ``wall`` is the last call's alone)."""
    timings = row.get("timings") or {}
    return sum(timings.values()) if timings else row.get("wall", float("nan"))


def per_stage(values: dict) -> str:
    """``stage value, ...`` of the stages with a value, rounded."""
    return ", ".join(f"{k} {v:.0f}" for k, v in values.items() if v)


def _pairs(out: Path) -> set:
    lines = (out / "pairs.txt").read_text().splitlines()
    return {tuple(sorted(line.split())) for line in lines if line.strip()}


def timed(name: str, fn, timings: dict, cpu: dict, memory: dict):
    """``fn()``, its wall time, CPU time and peak memory put under ``name``."""
    reset_peak_memory()
    t, c = time.perf_counter(), time.process_time()  # the process's threads, pycolmap's too
    result = fn()
    timings[name], memory[name] = round(time.perf_counter() - t, 3), peak_memory_mb()
    cpu[name] = round(time.process_time() - c, 3)
    return result


def run_colmap(scene: str, work: Path, args) -> dict:
    """COLMAP's SIFT pipeline on the default's pairs.txt, each step's time and peak memory."""
    out = work / "colmap"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    database, images = out / "database.db", REAL / scene / "images"
    timings, cpu, memory = {}, {}, {}

    def step(name, fn):
        return timed(name, fn, timings, cpu, memory)

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = args.resize_max
    mode = pycolmap.CameraMode.PER_IMAGE if PER_IMAGE[scene] else pycolmap.CameraMode.AUTO
    step(
        "features",
        lambda: pycolmap.extract_features(
            database, images, image_names=photo_names(scene, args.first), camera_mode=mode,
            extraction_options=extraction, device=pycolmap.Device.cpu,
        ),
    )  # fmt: skip
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = work / "default" / "pairs.txt"
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    step(
        "matching",
        lambda: pycolmap.match_image_pairs(
            database, pairing_options=pairing, verification_options=verification,
            device=pycolmap.Device.cpu,
        ),
    )  # fmt: skip
    options = mapper_options(len(photo_names(scene, args.first)), 0)
    models = step(
        "mapping", lambda: pycolmap.incremental_mapping(database, images, out / "sparse", options)
    )
    best = max(models, key=lambda k: models[k].num_reg_images()) if models else None
    return {
        "wall": sum(timings.values()),
        "timings": timings,
        "cpu_timings": cpu,
        "peak_memory_mb": memory,
        "pairs": len(_pairs(work / "default")),
        "model": str(out / "sparse" / str(best)) if best is not None else None,
        "num_models": len(models),
    }


def run_global(scene: str, method: str, work: Path, args) -> dict:
    """A kept run's database (``method`` without ``-global``) mapped again by GLOMAP."""
    source, out = work / method.removesuffix("-global"), work / method
    if not (source / "database.db").is_file():
        raise SystemExit(f"{source / 'database.db'}: run --methods {source.name} first")
    timings, cpu, memory = {}, {}, {}
    models = timed(
        "mapping",
        lambda: map_database(
            source / "database.db", REAL / scene / "images", out / "sparse",
            len(photo_names(scene, args.first)), mapper="global",
        ),
        timings, cpu, memory,
    )  # fmt: skip
    return {
        "wall": timings["mapping"],
        "timings": timings,
        "cpu_timings": cpu,
        "peak_memory_mb": memory,
        "pairs": len(_pairs(source)),
        "model": str(out / "sparse" / "0") if models else None,
        "num_models": len(models),
    }


def reference(scene: str) -> tuple[Path | None, dict | None]:
    """The reference model folder (the largest model of the COLMAP run from every pair) and that
    run's own cost, when build_real_reference.py made it."""
    if not (CACHE / scene / REFERENCE).is_file():
        return None, None
    stats = read_reference(CACHE / scene / REFERENCE)["stats"]
    models = [p.parent for p in (CACHE / scene / "colmap" / "sparse").glob("*/images.bin")]
    best = max(models, key=lambda p: pycolmap.Reconstruction(str(p)).num_reg_images())
    # COLMAP's steps alone (reference.h5 records them); a reference built while other work
    # shared the machine has no fair times: say so where they are quoted
    timings = stats.get("timings", {})
    cost = {"num_models": len(stats["models"]), "pairs": "all", "timings": timings}
    cost["wall"] = sum(timings.values()) if timings else float("nan")
    # sampled every 10 s by the session's queue script: the whole build (its DISK and SIFT
    # training features too), not COLMAP's steps alone
    log = CACHE / f"{scene}.mem.log"
    if log.is_file():
        peaks = [int(ln.split("VmHWM:")[1].split()[0]) for ln in log.read_text().splitlines()
                 if "VmHWM:" in ln]  # fmt: skip
        cost["peak_memory_mb"] = round(max(peaks) / 1024, 1) if peaks else None
    return best, {**cost, **model_stats(pycolmap.Reconstruction(str(best)), stats["images"])}


def metrics_of(row: dict, gt: Path | None, total: int) -> dict:
    """Against the reference ``gt`` (its registered images) when there is one, else the model's
    own numbers out of the ``total`` photos."""
    if row.get("model") is None or not Path(row["model"]).is_dir():
        return model_stats(None, total)
    if gt is None:
        return model_stats(pycolmap.Reconstruction(row["model"]), total)
    return evaluate(row["model"], gt)


def how_matched(out: Path) -> dict[tuple[str, str], str]:
    """How a default run in ``out`` matched each of its pairs (names sorted): "in a group"
    (connecting's LightGlue), "pass of k" (a CoMatcher pass of k sources) or "pairwise"; its
    schedule rebuilt from groups.json and pairs.txt as the pipeline builds it."""
    names, _, schedule = run_schedule(out)  # with the run's own gates
    kinds = {p: "in a group" for pairs in schedule.intra.values() for p in pairs}
    kinds |= {p: f"pass of {len(q.sources)}" for q in schedule.passes for p in q.pairs}
    kinds |= {p: "pairwise" for p in schedule.pairwise}
    return {tuple(sorted((names[i], names[j]))): k for (i, j), k in kinds.items()}


def opposite_views(database: Path, gt: Path, photos: set[str], kinds: dict) -> str:
    """How the verified pairs (15+ inliers) of ``database`` split between photos seen from the
    same side of the subject and photos whose reference viewing directions are over 90 degrees
    apart (look-alikes of a symmetric subject, when they share no reference point: how many
    share almost none is printed), over all pairs and over the pairs of ``photos``; and the
    opposite ones by how the default matched them (``kinds``, :func:`how_matched`), with their
    median inliers."""
    reference = pycolmap.Reconstruction(str(gt))
    R = poses(reference)[0]
    names = sorted(R)
    index = {n: i for i, n in enumerate(names)}
    covisibility = model_covisibility(reference, names)
    split = {"all": ([], []), "of those": ([], [])}
    by_kind: dict[str, list[int]] = {}
    unseen = 0
    for (a, b), k in verified_pairs(database, 15).items():
        if a in R and b in R:
            apart = bool(vector_angle_deg(R[a][2], R[b][2]) > 90)  # row 2: viewing direction
            unseen += apart and covisibility[index[a], index[b]] < 0.02
            split["all"][apart].append(k)
            if a in photos or b in photos:
                split["of those"][apart].append(k)
            if apart:
                by_kind.setdefault(kinds.get((a, b), "?"), []).append(k)
    (_, opposite), (near, far) = split["all"], split["of those"]
    kind_text = ", ".join(
        f"{kind} {len(v)} (median {np.median(v):.0f})" for kind, v in sorted(by_kind.items())
    )
    return (
        f"{len(opposite)} opposite-view pairs ({unseen} under 0.02 reference co-visibility; "
        f"median {np.median(opposite or [0]):.0f} inliers; "
        f"by how the default matched them: {kind_text}); pairs of those photos: {len(far)} "
        f"opposite with {sum(far)} inliers, {len(near)} same-side with {sum(near)} "
        f"({sum(far) / max(1, sum(near)):.2f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", nargs="+", default=list(PER_IMAGE), choices=list(PER_IMAGE))
    parser.add_argument("--methods", nargs="+", default=list(METHODS[:3]), choices=METHODS)
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench_collections")
    parser.add_argument("--first", type=int, help="a smoke run on the first N photos only")
    parser.add_argument("--weights", type=Path, help="the variant's multi-view file")
    parser.add_argument("--pass-min-overlap", type=float, help="the variant's pass gate")
    parser.add_argument("--pass-max-overlap", type=float, help="the variant's gate above")
    parser.add_argument("--suffix", help="the variant's name: default_SUFFIX")
    parser.add_argument(
        "--seeds", nargs="*", type=int, default=[],
        help="the pipeline runs verified and mapped again with each seed (e.g. 0 1 2)",
    )  # fmt: skip
    args = parser.parse_args()
    if "variant" in args.methods:
        if not args.suffix:
            parser.error("--methods variant needs --suffix NAME (its runs: default_NAME)")
        if args.weights is None and args.pass_min_overlap is None and args.pass_max_overlap is None:
            parser.error("--methods variant needs --weights FILE or --pass-min/max-overlap X")
        if args.weights is not None and not args.weights.is_file():
            parser.error(f"--weights {args.weights}: no such file")
    rows, recalls, sides = [], [], []
    for scene in args.scenes:
        work = args.work / (f"{scene}-first{args.first}" if args.first else scene)
        work.mkdir(parents=True, exist_ok=True)
        gt, ref_cost = reference(scene) if not args.first else (None, None)
        asked = [f"default_{args.suffix}" if m == "variant" else m for m in args.methods]
        methods = ["default", *(m for m in asked if m != "default")]
        for method in methods:
            path = work / f"{method}.json"
            config, features = None, None
            if method.endswith("-global"):
                row = kept_global_row(work, method)
            elif method != "colmap":  # the pipeline's runs
                config = pipeline_config(scene, method, work, args)
                row, features = kept_row(work, method, config)
            else:
                row = json.loads(path.read_text()) if path.is_file() else None
            if row is None:
                if method == "colmap":
                    row = run_colmap(scene, work, args)
                elif method.endswith("-global"):
                    row = run_global(scene, method, work, args)
                else:
                    row = run_pipeline(scene, method, work, config, features)
                path.write_text(json.dumps(row, indent=1))
            if method in asked:
                total = len(photo_names(scene, args.first))
                rows.append((scene, method, row, metrics_of(row, gt, total)))
        disk = [(mt, m) for sc, mt, _, m in rows if sc == scene and is_disk_database(mt)]
        if gt is not None and disk:
            off = set().union(*(m.get("images_above_30deg") or [] for _, m in disk))
            sides.append(f"{scene}: {len(off)} photos a DISK model turns > 30 deg off")
            kinds = how_matched(work / "default")
            for method, _ in disk:
                # a variant's own schedule (its pass gate moves pairs out of the passes)
                own = how_matched(work / method) if is_variant(method) else kinds
                report = opposite_views(work / method / "database.db", gt, off, own)
                sides.append(f"{scene} {method}: {report}")
        if ref_cost:
            rows.append((scene, "COLMAP, every pair (the reference)", ref_cost, ref_cost))
            # COLMAP's own minimum of 15 inliers for a verified pair
            inliers = verified_pairs(CACHE / scene / "colmap" / "database.db", 15)
            inliers = {tuple(sorted(p)): k for p, k in inliers.items()}
            chosen = _pairs(work / "default")
            n = len(photo_names(scene, None))
            strong = []
            for least in (15, 30, 50, 100):
                verified = {p for p, k in inliers.items() if k >= least}
                kept = len(chosen & verified)
                share = kept / len(verified) if verified else float("nan")
                strong.append(f"{least}+ inliers {kept}/{len(verified)} ({share:.3f})")
            missed = [k for p, k in inliers.items() if p not in chosen]
            recalls.append(
                f"{scene}: pairs.txt ({len(chosen)} pairs, {len(chosen) / n:.1f} per image) holds "
                f"of the pairs COLMAP verifies from every pair: {', '.join(strong)}; the pairs "
                f"it leaves out have a median of {np.median(missed) if missed else 0:.0f} inliers"
            )

    print(
        f"\nDISK {args.max_keypoints} at --resize-max {args.resize_max}; AUC and rotation error "
        "against the COLMAP reference from every pair (pseudo ground truth)"
    )
    print(
        "| scene | method | registered | points | track length | reproj. (px) | models "
        "| pairs | AUC@5 | AUC@10 | AUC@20 | rot. err. median (deg) | images above 30 deg "
        "| time per stage (s) "
        "| CPU per stage (s) | peak memory per stage (MB) | stages, total (s) |"
    )
    print("|" + "---|" * 17)
    for scene, method, row, m in rows:
        times = per_stage(row.get("timings", {}))
        cpu = per_stage(cpu_timings(row) or {}) or "-"
        mem = row.get("peak_memory_mb")
        mem = per_stage(mem) if isinstance(mem, dict) \
            else (f"{mem:.0f} (all steps)" if mem else "-")  # fmt: skip
        auc = [f"{m[k]:.1f}" if k in m else "-" for k in ("auc5", "auc10", "auc20")]
        rot = f"{m['rot_err_median_deg']:.2f}" if "rot_err_median_deg" in m else "-"
        far = m.get("rot_err_above_30deg")
        far = "-" if far is None else far
        total = m.get("total", "?")
        print(
            f"| {scene} | {method} | {m.get('registered', 0)}/{total} "
            f"| {m.get('num_points3D', 0)} | {m.get('mean_track_length', 0):.2f} "
            f"| {m.get('mean_reproj_error', 0):.2f} | {row.get('num_models', '-')} "
            f"| {row.get('pairs', '-')} | {' | '.join(auc)} | {rot} | {far} | {times} | {cpu} "
            f"| {mem} "
            f"| {total_time(row):.0f} |"
        )
        if row.get("same_pairs") is False:
            print(f"  (!) {scene} {method}: pairs.txt differs from the default's")
    print()
    print("\n".join(recalls))
    print("\n".join(sides))
    if args.seeds:
        seed_table(args, [(sc, mt) for sc, mt, _, _ in rows if is_disk_database(mt)])


def seed_table(args, runs: list[tuple[str, str]]) -> None:
    """``--seeds``: each pipeline run's matches verified and mapped again with every seed
    (its own cameras; seed 0 is the run's own), against the reference: means and each seed's
    AUC@5. What one incremental-mapping seed of a collection can and cannot tell apart."""
    print(f"\nverified and mapped again with seeds {args.seeds}, against the reference (means)")
    print(
        "| scene | method | registered | points | rot. err. median (deg) | AUC@5 | AUC@10 "
        "| AUC@5 per seed | registered per seed | above 30 deg per seed |"
    )
    print("|" + "---|" * 10)
    references = {scene: reference(scene)[0] for scene in {scene for scene, _ in runs}}
    for scene, method in runs:
        gt = references[scene]
        if gt is None or args.first:
            continue
        run = args.work / scene / method
        mean, per_seed = seed_metrics(run, REAL / scene, args.seeds, gt)
        aucs = " ".join(f"{m['auc5']:.1f}" for m in per_seed)
        print(
            f"| {scene} | {method} | {mean['registered']:.1f}/{per_seed[0]['total']} "
            f"| {mean['num_points3D']:.0f} | {mean['rot_err_median_deg']:.2f} | {mean['auc5']:.1f} "
            f"| {mean['auc10']:.1f} | {aucs} "
            f"| {' '.join(str(m['registered']) for m in per_seed)} "
            f"| {' '.join(str(m.get('rot_err_above_30deg', '-')) for m in per_seed)} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
