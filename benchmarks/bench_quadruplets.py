"""Quadruplet evaluation: one target and three sources, LightGlue pairwise vs CoMatcher.

Sets: synthetic scenes of the ``occluded`` and ``repetitive`` presets (24 views, 640x480;
quadruplets of co-visible views from the true overlap ``gt/overlap.npy``) and the shared scenes
fountain-P11 and Herz-Jesus-P8 (four consecutive images, the second one the target; DISK at
1024 px). Per quadruplet: DISK features (1024 points), intra-group tracks among the three sources
from ``connecting.connect_group`` with LightGlue and the true cameras, then the matches of each
source-target pair from each method, its relative pose (seeded RANSAC on the essential matrix
with the true intrinsics, ``colmap_db.verify_pair``) and its error max(rotation, translation
angle) against the truth. Reported: AUC@5/10/20 of the pose error, match precision (synthetic:
reprojection with the true depth within 3 px; real: symmetric epipolar distance within 3 px) and
matches per pair.

Methods: LightGlue pairwise; CoMatcher with correlation only (multiview off); CoMatcher full
(correlation + Source/Target Cross, whose untrained zero gates make them the identity).

    .venv/bin/python benchmarks/bench_quadruplets.py [--per-set 12] [--work /tmp/quads]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

from groupmatch.colmap_db import verify_pair
from groupmatch.connecting import connect_group
from groupmatch.evaluate import pose_auc, rotation_angle_deg, vector_angle_deg
from groupmatch.features import extract_image
from groupmatch.features.disk import DISK
from groupmatch.images import read_image
from groupmatch.models.comatcher import CoMatcher, match_group, pair_matcher
from groupmatch.models.lightglue import LightGlue, match_pair
from groupmatch.synthetic import synthesize
from groupmatch.synthetic.geometry import load_ground_truth, project_keypoints

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
SYNTH = {"synth-occluded": "occluded", "synth-repetitive": "repetitive"}
REAL = ("fountain-P11", "Herz-Jesus-P8")
NO_ADAPT = {"depth_confidence": -1, "width_confidence": -1}


def camera(g: dict) -> pycolmap.Camera:
    K = g["K"]
    cam = pycolmap.Camera(
        model="PINHOLE",
        width=g["width"],
        height=g["height"],
        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
    )
    cam.has_prior_focal_length = True
    return cam


def synth_quadruplets(overlap: np.ndarray, count: int, min_overlap: float) -> list[list[int]]:
    """[target, s1, s2, s3] with every pair co-visible (both directions >= min_overlap);
    sources chosen greedily by overlap with the target, one quadruplet per target."""
    o = np.minimum(overlap, overlap.T)
    quads = []
    for t in range(len(o)):
        cand = [s for s in np.argsort(-o[t], kind="stable") if s != t and o[t, s] >= min_overlap]
        chosen: list[int] = []
        for s in cand:
            if all(o[s, c] >= min_overlap for c in chosen):
                chosen.append(int(s))
            if len(chosen) == 3:
                quads.append([t, *chosen])
                break
    step = max(1, len(quads) // count)
    return quads[::step][:count]


def pose_error(tvg: pycolmap.TwoViewGeometry, g0: dict, g1: dict) -> float:
    """max(rotation, translation-direction) error in degrees of the source-to-target pose."""
    if len(tvg.inlier_matches) < 5:
        return np.inf
    R_gt = g1["R"] @ g0["R"].T
    t_gt = g1["t"] - R_gt @ g0["t"]
    pose = tvg.cam2_from_cam1
    R = pose.rotation.matrix()
    err_t = vector_angle_deg(np.asarray(pose.translation), t_gt)
    return float(max(rotation_angle_deg(R.T @ R_gt), np.nan_to_num(err_t, nan=180.0)))


def fundamental(g0: dict, g1: dict) -> np.ndarray:
    R = g1["R"] @ g0["R"].T
    t = g1["t"] - R @ g0["t"]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(g1["K"]).T @ tx @ R @ np.linalg.inv(g0["K"])


def correct_matches(
    x0: np.ndarray, x1: np.ndarray, g0: dict, g1: dict, depths: tuple | None, px: float = 3.0
) -> np.ndarray:
    if len(x0) == 0:
        return np.zeros(0, bool)
    if depths is not None:
        proj, visible = project_keypoints(
            x0, depths[0], g0["K"], g0["R"], g0["t"], g1["K"], g1["R"], g1["t"], depths[1]
        )
        return visible & (np.linalg.norm(proj - x1, axis=1) < px)
    F = fundamental(g0, g1)
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    l1, l0 = h0 @ F.T, h1 @ F
    alg = np.abs(np.sum(h1 * l1, 1))
    dist = np.maximum(
        alg / np.linalg.norm(l1[:, :2], axis=1), alg / np.linalg.norm(l0[:, :2], axis=1)
    )
    return dist < px


def scene_groups(name: str, work: Path, per_set: int) -> tuple[Path, list[list[int]], list[str]]:
    if name in SYNTH:
        out = work / name
        if not (out / "gt" / "overlap.npy").is_file():
            synthesize(out, num_images=24, seed=0, preset=SYNTH[name])
        names = sorted(p.name for p in (out / "images").iterdir())
        quads = synth_quadruplets(np.load(out / "gt" / "overlap.npy"), per_set, 0.25)
        return out, quads, names
    scene = DATASETS / name
    names = sorted(p.name for p in (scene / "images").iterdir())
    quads = [[k + 1, k, k + 2, k + 3] for k in range(len(names) - 3)][:per_set]
    return scene, quads, names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-set", type=int, default=12, help="quadruplets per set")
    parser.add_argument("--keypoints", type=int, default=1024)
    parser.add_argument("--work", type=Path, default=Path("/tmp/groupmatch_quadruplets"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sets", nargs="*", default=[*SYNTH, *REAL])
    parser.add_argument(
        "--theta", type=float, nargs=2, default=None, help="CoMatcher theta (start, end)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    extractor = DISK({"max_keypoints": args.keypoints}, device="cpu")
    lightglue = LightGlue(NO_ADAPT).eval()
    extra = {} if args.theta is None else {"theta": tuple(args.theta)}
    methods = {
        "LightGlue pairwise": None,
        "CoMatcher correlation only": CoMatcher({"multiview": False, **extra}).eval(),
        "CoMatcher full (untrained gates)": CoMatcher(extra).eval(),
    }
    rows = []
    start = time.time()
    for set_name in args.sets:
        scene, quads, names = scene_groups(set_name, args.work, args.per_set)
        gt = load_ground_truth(scene)
        resize = None if set_name in SYNTH else 1024
        feats: dict[int, dict] = {}
        stats = {k: {"err": [], "correct": 0, "total": 0} for k in methods}
        for quad in quads:
            for k in quad:
                if k not in feats:
                    image = read_image(scene / "images" / names[k])
                    feats[k] = extract_image(extractor, image, resize)
            target, sources = quad[0], quad[1:]
            g = [gt[names[k]] for k in quad]
            cams = [camera(x) for x in g]
            src_feats = [feats[k] for k in sources]
            tracks, _ = connect_group(src_feats, pair_matcher(lightglue), cams[1:])
            depth_t = g[0]["depth"]() if g[0]["depth"] else None
            for method, model in methods.items():
                if model is None:
                    results = [match_pair(lightglue, f, feats[target]) for f in src_feats]
                else:
                    results = match_group(model, feats[target], src_feats, tracks)
                for s, (matches, _) in enumerate(results):
                    f0, f1, g0 = src_feats[s], feats[target], g[s + 1]
                    tvg = verify_pair(
                        cams[s + 1], f0["keypoints"], cams[0], f1["keypoints"], matches, 4.0, 0
                    )
                    stats[method]["err"].append(pose_error(tvg, g0, g[0]))
                    depths = None if depth_t is None else (g0["depth"](), depth_t)
                    ok = correct_matches(
                        f0["keypoints"][matches[:, 0]],
                        f1["keypoints"][matches[:, 1]],
                        g0,
                        g[0],
                        depths,
                    )
                    stats[method]["correct"] += int(ok.sum())
                    stats[method]["total"] += len(matches)
        for method, st in stats.items():
            auc = pose_auc(np.array(st["err"]))
            prec = 100 * st["correct"] / max(st["total"], 1)
            pairs = len(st["err"])
            rows.append((set_name, len(quads), method, *auc, prec, st["total"] / max(pairs, 1)))
        print(f"{set_name}: {len(quads)} quadruplets, {time.time() - start:.0f} s", flush=True)
    theta = [round(t, 3) for t in methods["CoMatcher full (untrained gates)"].theta[1:]]
    print(f"\nDISK {args.keypoints} points; CoMatcher theta per layer 1..L-1: {theta}")
    print("| set | quads | method | AUC@5 | AUC@10 | AUC@20 | precision % | matches/pair |")
    print("|---|---|---|---|---|---|---|---|")
    for set_name, nq, method, a5, a10, a20, prec, cnt in rows:
        print(
            f"| {set_name} | {nq} | {method} | {a5:.1f} | {a10:.1f} | {a20:.1f} | {prec:.1f} | "
            f"{cnt:.0f} |"
        )


if __name__ == "__main__":
    main()
