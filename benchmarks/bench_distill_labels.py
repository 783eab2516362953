"""How far the reference labels reach on real training groups, and how far the distillation
labels (``optim.distill_weight``) take them: per scene, over evenly spaced groups, the source
keypoints (each image's best ``data.max_keypoints``), those the reference labels as matched and
unmatched, those ``losses.distillation_labels`` labels from pairwise LightGlue's decisions, and
LightGlue's matches. Reads the label caches (``data.real.cache``) that training builds.

    .venv/bin/python benchmarks/bench_distill_labels.py --config configs/train_comatcher_v5.yaml \\
        --scenes bird-carving blowtorch can --groups 6
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from groupmatch.training.batching import group_batch, load_scene
from groupmatch.training.config import load_config
from groupmatch.training.losses import distillation_labels
from groupmatch.training.real import real_conf
from groupmatch.training.records import CACHE
from groupmatch.training.train import lightglue_teacher


def scene_counts(scene: dict, teacher, groups: int, max_keypoints: int) -> dict[str, int]:
    """The counts of the table's row over ``groups`` evenly spaced groups of ``scene``."""
    total = dict.fromkeys(("keypoints", "match", "unmatched", "d_match", "d_unmatched", "lg"), 0)
    picked = np.linspace(0, len(scene["groups"]) - 1, groups).round().astype(int)
    for k in sorted(set(picked.tolist())):
        data = group_batch(scene, scene["groups"][k], max_keypoints)
        with torch.no_grad():
            out = teacher(data)
        d0, _ = distillation_labels(
            data["labels0"], data["labels1"], out["matches0"], out["matches1"], data["mask_s"]
        )
        valid = data["mask_s"].bool()
        labels, distilled = data["labels0"][valid], d0[valid]
        for key, count in (
            ("keypoints", valid.sum()), ("match", (labels >= 0).sum()),
            ("unmatched", (labels == -1).sum()), ("d_match", (distilled >= 0).sum()),
            ("d_unmatched", (distilled == -1).sum()), ("lg", (out["matches0"][valid] >= 0).sum()),
        ):  # fmt: skip
            total[key] += int(count)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/train_comatcher_v5.yaml"))
    parser.add_argument("--scenes", nargs="+", required=True)
    parser.add_argument("--groups", type=int, default=6, help="groups per scene")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    conf = load_config(args.config)
    teacher = lightglue_teacher(conf["model"], "cpu")
    cache = Path(real_conf(conf["data"])["cache"])
    print("| scene | groups | source keypoints | labelled: matched / unmatched | distilled: "
          "matched / unmatched | LightGlue's matches |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name in args.scenes:
        path = cache / name / CACHE
        if not path.is_file():
            raise SystemExit(f"{path} does not exist: build it with groupmatch train --config ...")
        c = scene_counts(load_scene(path), teacher, args.groups, conf["data"]["max_keypoints"])
        share = 100 * (c["match"] + c["unmatched"]) / max(c["keypoints"], 1)
        print(
            f"| {name} | {args.groups} | {c['keypoints']} | {c['match']} / {c['unmatched']} "
            f"({share:.1f}%) | {c['d_match']} / {c['d_unmatched']} | {c['lg']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
