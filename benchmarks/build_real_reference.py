"""Reference geometry, labels and groups of the real photo sets in ``../shared/datasets/real``.

Per scene, under ``data.real.cache`` (``out/real/<scene>/``, never committed), each step skipped
when done, so an interrupted run resumes where it stopped:

1. SIFT (8192) and DISK (2048) features at the stored resolution (``sift.h5``, ``disk.h5``);
2. ``reference.h5`` (``groupmatch.reference``): scenes with ``gt/`` get points triangulated with
   the ground-truth cameras fixed; the others a COLMAP SIFT reconstruction (exhaustive
   matching, incremental mapping; ``data.real.colmap.<scene>`` gives the camera settings);
3. with ``--labels``, the label caches of the config's train and validation scenes
   (``training/real.py``: sparse labels, co-visibility groups, tracks as inference builds them).

It prints one table row per scene: images, registered, points and mean track length per feature
kind, mean reprojection error, median triangulation angle, groups and label counts.

    .venv/bin/python benchmarks/build_real_reference.py --config configs/train_comatcher_real.yaml
    .venv/bin/python benchmarks/build_real_reference.py --config ... --labels
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from groupmatch.reference import read_reference
from groupmatch.training.batching import data_stats, load_scene
from groupmatch.training.config import load_config
from groupmatch.training.real import (
    REFERENCE_FEATURES,
    build_reference,
    build_scene,
    real_conf,
    scene_seed,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="training config with a data.real block")
    parser.add_argument("--scenes", nargs="*", help="default: every scene of data.real.datasets")
    parser.add_argument("--labels", action="store_true", help="also build the label caches")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    conf = load_config(args.config)["data"]
    rconf = real_conf(conf)
    root = Path(rconf["datasets"])
    scenes = args.scenes or sorted(p.name for p in root.iterdir() if (p / "images").is_dir())
    split_of = {s: "train" for s in rconf["train_scenes"]}
    split_of.update({s: "val" for s in rconf["val_scenes"]})
    rows = []
    for scene in scenes:
        t = time.time()
        ref = read_reference(build_reference(scene, rconf))
        st = ref["stats"]
        row = {
            "scene": scene,
            "split": split_of.get(scene, "-"),
            "source": ref["source"],
            "images": len(ref["names"]),
            "registered": int(ref["registered"].sum()),
            "points": len(ref["points3D"]),
            "mean_reprojection": float(ref["error"].mean()) if len(ref["error"]) else 0.0,
            "median_angle": float(st.get("median_angle", 0.0))
            if ref["source"] == "colmap"
            else float(
                sum(st[k]["median_angle"] * st[k]["points"] for k in REFERENCE_FEATURES)
                / max(len(ref["points3D"]), 1)
            ),  # fmt: skip
            "per_kind": {
                k: (st[k]["points"], round(st[k]["mean_track_length"], 2))
                for k in REFERENCE_FEATURES
                if k in st
            },
            "reference_s": round(time.time() - t, 1),
        }
        if ref["source"] == "colmap":
            row["models"] = st["models"]
            row["colmap_points"] = st["points"]
            row["track_length"] = round(st["mean_track_length"], 2)
            row["per_kind"] = {
                k: (v["points"], round(v["mean_track_length"], 2))
                for k, v in (st.get("triangulated") or {}).items()
                if k in REFERENCE_FEATURES
            }
        if args.labels and scene in split_of:
            t = time.time()
            cache = build_scene(scene, conf, scene_seed(rconf, scene), progress=False)
            row.update({k: v for k, v in data_stats([load_scene(cache)]).items() if k != "scenes"})
            row["labels_s"] = round(time.time() - t, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(
        "\n| scene | split | reference | images | registered | points (n, track length) "
        "| reproj. (px) | median angle | groups | pairs | true matches / pair | unmatched / pair |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        kinds = ", ".join(f"{k} {n} ({tl})" for k, (n, tl) in r["per_kind"].items())
        if r["source"] == "colmap":
            added = "".join(f" + {k} {n} ({tl})" for k, (n, tl) in r["per_kind"].items())
            kinds = f"{r['colmap_points']} ({r['track_length']}){added}; models {r['models']}"
        print(
            f"| {r['scene']} | {r['split']} | {r['source']} | {r['images']} | {r['registered']} "
            f"| {kinds} | {r['mean_reprojection']:.2f} | {r['median_angle']:.1f} "
            f"| {r.get('groups', '-')} | {r.get('pairs', '-')} "
            f"| {r.get('mean_true_matches', float('nan')):.0f} "
            f"| {r.get('mean_unmatched', float('nan')):.0f} |"
        )


if __name__ == "__main__":
    main()
