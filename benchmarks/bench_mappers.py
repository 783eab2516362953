"""Global (GLOMAP) against incremental (COLMAP) mapping on one database of a large synthetic scene.

Builds the scene (cached in ``--work``), runs ``reconstruct`` up to the database once (SIFT +
mutual NN by default, the known camera), then maps that same database with each mapper and
thread count, and prints a Markdown table: registered images, points, rotation error, AUC@5/10
against the ground truth, wall time, and the time as a ratio of incremental on one thread (the
default, reproducible setting) in the same run.

    .venv/bin/python benchmarks/bench_mappers.py                  # 100 images, occluded preset
    .venv/bin/python benchmarks/bench_mappers.py --num-images 40 --json out/mappers.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from bench_reconstruct import known_camera

from groupmatch.config import load_config
from groupmatch.evaluate import evaluate
from groupmatch.mapping import reconstruct as map_database
from groupmatch.pipeline import reconstruct
from groupmatch.synthetic import synthesize

VARIANTS = (("incremental", 1), ("incremental", -1), ("global", 1), ("global", -1))


def build_database(images: Path, gt: Path, out: Path, args) -> dict:
    model, params = known_camera(gt)
    config = load_config(
        None,
        {
            "features": {"type": args.features, "max_keypoints": args.max_keypoints},
            "matcher": {"type": args.matcher},
            "camera": {"model": model, "params": params},
        },
    )
    return reconstruct(images, out, config, progress=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-images", type=int, default=100)
    parser.add_argument("--preset", default="occluded")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--features", default="sift")
    parser.add_argument("--matcher", default="nn")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--work", type=Path, default=Path("out/bench_mappers"))
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()

    scene = args.work / f"{args.preset}-{args.num_images}-{args.seed}"
    if not (scene / "gt").is_dir():
        synthesize(scene, num_images=args.num_images, seed=args.seed, preset=args.preset)
    out = args.work / f"run-{scene.name}-{args.features}+{args.matcher}-{args.max_keypoints}"
    summary = build_database(scene / "images", scene / "gt", out, args)
    n = summary["total"]
    print(
        f"scene: {args.preset}, {n} images, seed {args.seed}; {args.features}+{args.matcher}, "
        f"{summary['pairs']} pairs; {os.cpu_count()} CPUs\n"
    )
    rows = []
    for mapper, threads in VARIANTS:
        sparse = out / f"sparse-{mapper}-{threads}"
        start = time.perf_counter()
        models = map_database(
            out / "database.db",
            scene / "images",
            sparse,
            n,
            fix_intrinsics=True,
            mapper=mapper,
            num_threads=threads,
        )
        wall = time.perf_counter() - start
        metrics = evaluate(sparse / "0", scene / "gt") if models else {}
        rows.append(
            {
                "mapper": mapper,
                "threads": threads,
                "models": len(models),
                "time_s": round(wall, 2),
                **{k: metrics.get(k) for k in ("registered", "num_points3D", "auc5", "auc10")},
                "rot_err_median_deg": metrics.get("rot_err_median_deg"),
            }
        )
    base = rows[0]["time_s"]
    print(
        "| mapper | threads | models | registered | points | rot. err. (deg) | AUC@5 | AUC@10 "
        "| time (s) | time / incremental-1 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        threads = "all" if r["threads"] == -1 else r["threads"]
        print(
            f"| {r['mapper']} | {threads} | {r['models']} | {r['registered']}/{n} "
            f"| {r['num_points3D']} | {r['rot_err_median_deg']:.3f} | {r['auc5']:.1f} "
            f"| {r['auc10']:.1f} | {r['time_s']:.1f} | {r['time_s'] / base:.2f} |"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
