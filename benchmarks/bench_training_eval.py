"""Validation of the trained multi-view modules: LightGlue vs CoMatcher untrained / trained and
the trained model with each ablation switch off.

Groups: the validation split of ``configs/train_comatcher.yaml`` (its own scene seeds and texture
photos, never seen in training; built on first use), ``--max-groups`` of them evenly spaced, DISK
features with each image's best ``data.max_keypoints`` points, intra-group tracks from the true
matches among the sources. Per source-target pair: match precision and recall against the
depth labels (3 px match / 5 px unmatched; predictions on ignored points do not count) and the
relative pose from the matches (pycolmap essential-matrix LO-RANSAC, true intrinsics, seed 0,
1 px), summarised as AUC@5/10/20 of max(rotation, translation angle) error.

LightGlue runs pair by pair (adaptive depth and width off, as CoMatcher's trunk).

    .venv/bin/python benchmarks/bench_training_eval.py [--weights PATH] [--threads 1]
        [--max-groups 24] [--json out/training/eval.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from groupmatch.models.comatcher import CoMatcher
from groupmatch.models.lightglue import LightGlue, match_pair
from groupmatch.training.batching import load_scene
from groupmatch.training.config import load_config
from groupmatch.training.metrics import evaluate_groups
from groupmatch.training.synthetic import build_split

ROOT = Path(__file__).resolve().parents[1]


def lightglue_predict(model: LightGlue):
    def predict(data: dict[str, torch.Tensor]) -> torch.Tensor:
        target = {
            "keypoints": (data["keypoints_t"] + 0.5).numpy(),
            "descriptors": data["descriptors_t"].numpy(),
            "image_size": data["image_size_t"].numpy(),
        }
        m, n = data["keypoints_s"].shape[:2]
        out = torch.full((m, n), -1, dtype=torch.long)
        for k in range(m):
            nk = int(data["mask_s"][k].sum())
            source = {
                "keypoints": (data["keypoints_s"][k, :nk] + 0.5).numpy(),
                "descriptors": data["descriptors_s"][k, :nk].numpy(),
                "image_size": data["image_size_s"][k].numpy(),
            }
            idx, _ = match_pair(model, source, target)
            out[k, torch.from_numpy(idx[:, 0])] = torch.from_numpy(idx[:, 1])
        return out

    return predict


def comatcher_predict(model: CoMatcher):
    return lambda data: model(data)["matches0"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "train_comatcher.yaml")
    parser.add_argument(
        "--weights", type=Path, default=ROOT / "groupmatch" / "weights" / "comatcher_disk.pt"
    )
    parser.add_argument("--max-groups", type=int, default=24)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="results file (merged into)")
    parser.add_argument(
        "--methods", nargs="*", default=None, help="subset of the rows (default: all)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    conf = load_config(args.config)
    scenes = [load_scene(p) for p in build_split(conf["data"], "val", progress=False)]
    kp = conf["data"]["max_keypoints"]
    methods = {
        "LightGlue (pairwise)": lambda: lightglue_predict(
            LightGlue(depth_confidence=-1, width_confidence=-1).eval()
        ),
        "CoMatcher untrained": lambda: comatcher_predict(CoMatcher().eval()),
        "CoMatcher trained": lambda: comatcher_predict(CoMatcher(mv_weights=args.weights).eval()),
        "trained, multiview off": lambda: comatcher_predict(
            CoMatcher(mv_weights=args.weights, multiview=False).eval()
        ),
        "trained, geometric off": lambda: comatcher_predict(
            CoMatcher(mv_weights=args.weights, geometric=False).eval()
        ),
        "trained, correlation off": lambda: comatcher_predict(
            CoMatcher(mv_weights=args.weights, correlation=False).eval()
        ),
    }
    results = {}
    if args.json and args.json.is_file():
        previous = json.loads(args.json.read_text())
        if previous.get("groups") == args.max_groups:
            results = previous["results"]
    for name, make in methods.items():
        if args.methods is not None and name not in args.methods:
            continue
        t0 = time.time()
        with torch.inference_mode():
            results[name] = evaluate_groups(make(), scenes, args.max_groups, kp, spread=True)
        results[name]["seconds"] = time.time() - t0
        print(name, {k: round(v, 2) for k, v in results[name].items()}, flush=True)

    results = {k: results[k] for k in methods if k in results}
    pairs = int(next(iter(results.values()))["pairs"])
    groups = args.max_groups
    print(f"\n{groups} validation groups ({pairs} source-target pairs), {kp} keypoints per image\n")
    print("| method | precision % | recall % | AUC@5 | AUC@10 | AUC@20 | matches/pair |")
    print("|---|---|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['precision']:.1f} | {r['recall']:.1f} | {r['auc@5']:.1f} | "
            f"{r['auc@10']:.1f} | {r['auc@20']:.1f} | {r['matches_per_pair']:.0f} |"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"groups": groups, "results": results}, indent=1))


if __name__ == "__main__":
    main()
