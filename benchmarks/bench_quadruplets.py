"""Quadruplet evaluation: one target and three sources, LightGlue pairwise vs CoMatcher.

Two splits, so that CoMatcher's defaults are chosen on data the evaluation does not see:

- ``eval``: synthetic scenes of the ``occluded`` and ``repetitive`` presets (seed 0; 24 views,
  640x480; quadruplets of co-visible views from the true overlap ``gt/overlap.npy``) and the shared
  scenes fountain-P11 and Herz-Jesus-P8 (four consecutive images, the second one the target;
  DISK at 1024 px); even RANSAC seeds (0, 2, 4, ...).
- ``tune``: the same presets rendered with seed 1 (other scenes) and templeRing (four consecutive
  images); odd RANSAC seeds (1, 3, 5, ...).
- ``real-val``: the real validation scenes of the training issue, kangaroo and milk
  (``../shared/datasets/real``, never trained on; a tuning split as well: odd seeds). Cameras are
  the ground truth of ``out/real/<scene>/reference.h5`` (``benchmarks/build_real_reference.py``),
  distortion included; quadruplets are drawn as the training groups are (``records.pick_groups``:
  each source's co-visibility with the target, from the reference points, in [0.1, 0.7]; wide
  baselines included), evenly over the targets; DISK at the stored resolution.

Per quadruplet: DISK features (1024 points), intra-group tracks among the three sources from
``connecting.connect_group`` with the pipeline's LightGlue matcher and the true cameras, then the
matches of each source-target pair from each method, its relative pose (seeded RANSAC on the
essential matrix with the true intrinsics, ``colmap_db.verify_pair``, once per RANSAC seed,
``--ransac-seeds`` of them) and its error max(rotation, translation angle) against the truth.
Reported: AUC@5/10/20 of the pose errors of all pairs and seeds, match precision (synthetic:
reprojection with the true depth within 3 px; real: symmetric epipolar distance within 3 px),
matches per pair, layers run, the AUC@5 difference to LightGlue at the same depth setting
(all layers, or adaptive depth) with its standard error over the pairs, and the share of the
intra-group track links (observation pairs of one track, each source pair once) that are correct
by the same test as the matches: what the track-based parts of CoMatcher are given.

Why several RANSAC seeds: a method that changes one match changes the whole sequence of RANSAC
samples, so with one seed a pair's pose error moves by RANSAC's own spread, which is not the
method's doing; averaging over seeds takes most of that noise out of the differences. On the
repetitive scene a few pairs decide the AUC@5, each recovered by only some of the RANSAC runs, so
the defaults are 20 quadruplets per set (the real scenes have fewer: four consecutive images)
and 20 seeds per pair.

Methods: LightGlue pairwise with all layers and with its default adaptivity (depth 0.95, width
0.99, as the pipeline matches pairs); CoMatcher untrained (zero gates: Source/Target Cross are the
identity, correlation on) with all layers and with its default adaptivity. CoMatcher's
correlation defaults (``theta`` rising from 0.8 to 0.95, ``confident_mates`` off) were picked on
the ``tune`` split as the setting whose smallest AUC@5 difference to LightGlue over the tuning sets
was largest.
``--comatcher`` replaces the CoMatcher rows by the given configurations (JSON objects over the
defaults), e.g. for a theta sweep. Features, tracks and LightGlue's matches are cached under
``--cache`` (delete it after changing those stages).

    .venv/bin/python benchmarks/bench_quadruplets.py --split eval --threads 1
    .venv/bin/python benchmarks/bench_quadruplets.py --split tune --comatcher '{}' \\
        '{"theta": [0.3, 0.7]}' '{"confident_mates": true}'
    .venv/bin/python benchmarks/bench_quadruplets.py --split real-val --comatcher \
        '{"mv_weights": "groupmatch/weights/comatcher_disk.pt", "correlation": false}'
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

from groupmatch.colmap_db import verify_pair
from groupmatch.connecting import DEFAULT_MIN_TRACK_SCORE, connect_group
from groupmatch.evaluate import pose_auc, pose_error_deg
from groupmatch.features import extract_image
from groupmatch.features.disk import DISK
from groupmatch.images import read_image
from groupmatch.matching import LightGlueMatcher
from groupmatch.models.comatcher import CoMatcher, group_inputs
from groupmatch.models.lightglue import LightGlue, match_pair
from groupmatch.reference import REFERENCE, normalized, read_reference, reference_covisibility
from groupmatch.synthetic import synthesize
from groupmatch.synthetic.geometry import load_ground_truth, project_keypoints
from groupmatch.tracks import track_links
from groupmatch.training.records import pick_groups

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
REAL = ROOT / "out" / "real"  # build_real_reference.py's caches
# set name -> (synthetic preset, scene seed), None for a shared real scene, or "real" for a
# scene of the real photo sets with a reference
SPLITS = {
    "eval": {
        "synth-occluded": ("occluded", 0),
        "synth-repetitive": ("repetitive", 0),
        "fountain-P11": None,
        "Herz-Jesus-P8": None,
    },
    "tune": {
        "synth-occluded-seed1": ("occluded", 1),
        "synth-repetitive-seed1": ("repetitive", 1),
        "templeRing": None,
    },
    "real-val": {"kangaroo": "real", "milk": "real"},
}
# seeds step by 2: the eval split never shares one with the tuning splits (tune, real-val)
FIRST_RANSAC_SEED = {"eval": 0, "tune": 1, "real-val": 1}
NO_ADAPT = {"depth_confidence": -1, "width_confidence": -1}
DEFAULT_VARIANTS = ['{"depth_confidence": -1, "width_confidence": -1}', "{}"]


def camera(g: dict) -> pycolmap.Camera:
    if "camera" in g:  # a real scene's own camera, distortion included
        return g["camera"]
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
    pose = tvg.cam2_from_cam1
    return pose_error_deg(
        pose.rotation.matrix(), pose.translation, g0["R"], g0["t"], g1["R"], g1["t"]
    )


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
    if "camera" in g0:  # the epipolar test holds on undistorted pixels
        x0, x1 = undistorted(g0, x0), undistorted(g1, x1)
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    l1, l0 = h0 @ F.T, h1 @ F
    alg = np.abs(np.sum(h1 * l1, 1))
    dist = np.maximum(
        alg / np.linalg.norm(l1[:, :2], axis=1), alg / np.linalg.norm(l0[:, :2], axis=1)
    )
    return dist < px


def undistorted(g: dict, x: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of an ideal pinhole camera with ``g["K"]``, for a real camera's pixels."""
    n = normalized(g["camera"], x)
    return n @ g["K"][:2, :2].T + g["K"][:2, 2]


def real_scene(name: str, per_set: int) -> tuple[Path, list[list[int]], list[str], dict]:
    """Images, quadruplets, names and ground truth (as ``load_ground_truth``'s, plus each
    image's ``camera``) of a real scene from its reference."""
    path = REAL / name / REFERENCE
    if not path.is_file():
        raise SystemExit(
            f"{path} does not exist: run benchmarks/build_real_reference.py --config "
            f"configs/train_comatcher_real.yaml --scenes {name}"
        )
    ref = read_reference(path)
    keep = np.flatnonzero(ref["registered"])
    O = reference_covisibility(ref)[np.ix_(keep, keep)]
    groups = pick_groups(O, np.random.default_rng(0), (3, 3), (0.1, 0.7))
    picked = np.linspace(0, len(groups) - 1, min(per_set, len(groups))).round().astype(int)
    quads = [[int(keep[t]), *(int(keep[s]) for s in src)] for t, src in (groups[k] for k in picked)]
    gt = {}
    for k in keep:
        cam = ref["cameras"][k]
        gt[ref["names"][k]] = {
            "K": cam.calibration_matrix(), "R": ref["R"][k], "t": ref["t"][k], "camera": cam,
            "width": cam.width, "height": cam.height, "depth": None,
        }  # fmt: skip
    return DATASETS / "real" / name, quads, list(ref["names"]), gt


def scene_groups(
    name: str, spec: tuple[str, int] | None, work: Path, per_set: int
) -> tuple[Path, list[list[int]], list[str]]:
    if spec is not None:
        out = work / name
        if not (out / "gt" / "overlap.npy").is_file():
            synthesize(out, num_images=24, seed=spec[1], preset=spec[0])
        names = sorted(p.name for p in (out / "images").iterdir())
        quads = synth_quadruplets(np.load(out / "gt" / "overlap.npy"), per_set, 0.25)
        return out, quads, names
    scene = DATASETS / name
    names = sorted(p.name for p in (scene / "images").iterdir())
    quads = [[k + 1, k, k + 2, k + 3] for k in range(len(names) - 3)][:per_set]
    return scene, quads, names


class Cache:
    """npz files of one set under ``root``: features per image, tracks and LightGlue matches per
    quadruplet."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def get(self, key: str, compute) -> dict[str, np.ndarray]:
        path = self.root / f"{key}.npz"
        if path.is_file():
            with np.load(path) as z:
                return dict(z)
        value = compute()
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **value)
        tmp.replace(path)
        return value


def comatcher_matches(model: CoMatcher, target: dict, sources: list[dict], tracks) -> tuple:
    """Per source (K, 2) matches into the target, and the number of layers run."""
    with torch.inference_mode():
        pred = model(group_inputs(target, sources, tracks))
    out = []
    for k, f in enumerate(sources):
        m0 = pred["matches0"][k, : len(f["keypoints"])].numpy()
        out.append(np.stack([np.flatnonzero(m0 > -1), m0[m0 > -1]], -1).reshape(-1, 2))
    return out, pred["stop"]


def track_precision(
    tracks: list[np.ndarray], feats: list[dict], g: list[dict], depths: list | None
) -> tuple[int, int]:
    """(correct, total) over the pairs of observations that share an intra-group track, each
    pair of sources once, checked as the matches are (``correct_matches``)."""
    correct = total = 0
    for i, j, u, v in track_links(tracks):
        pair_depths = None if depths is None else (depths[i], depths[j])
        x0, x1 = feats[i]["keypoints"][u], feats[j]["keypoints"][v]
        correct += int(correct_matches(x0, x1, g[i], g[j], pair_depths).sum())
        total += len(u)
    return correct, total


def paired_delta_se(err: np.ndarray, ref: np.ndarray, threshold: float = 5.0) -> float:
    """Standard error, in AUC points, of the mean over pairs of the per-pair difference of
    max(0, 1 - error / threshold) (averaged over seeds): the AUC difference's noise over pairs.
    ``err``, ``ref``: (pairs, seeds) pose errors of a method and of its reference."""

    def score(e: np.ndarray) -> np.ndarray:
        e = np.nan_to_num(np.asarray(e, float), nan=np.inf)
        return np.clip(1 - e / threshold, 0, None).mean(1)

    d = score(err) - score(ref)
    return float(100 * d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")


def pairs_as_arrays(results: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    return {f"m{k}": idx for k, (idx, _) in enumerate(results)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=sorted(SPLITS), default="eval")
    parser.add_argument("--per-set", type=int, default=20, help="quadruplets per set")
    parser.add_argument("--keypoints", type=int, default=1024)
    parser.add_argument("--work", type=Path, default=Path("/tmp/groupmatch_quadruplets"))
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "bench_quads")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ransac-seeds", type=int, default=20, help="RANSAC runs per pair")
    parser.add_argument("--sets", nargs="*", default=None, help="default: all of the split")
    parser.add_argument(
        "--comatcher", nargs="*", default=DEFAULT_VARIANTS, help="CoMatcher confs (JSON)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split = SPLITS[args.split]
    seeds = [FIRST_RANSAC_SEED[args.split] + 2 * k for k in range(args.ransac_seeds)]
    extractor = DISK({"max_keypoints": args.keypoints}, device="cpu")
    pair_matcher = LightGlueMatcher({"batch_size": 8}, device="cpu")
    lightglue = {"full": LightGlue(NO_ADAPT).eval(), "adaptive": LightGlue().eval()}
    variants = {v: CoMatcher(json.loads(v)).eval() for v in args.comatcher}
    methods = [f"LightGlue {k}" for k in lightglue] + [f"CoMatcher {v}" for v in variants]
    rows = []
    start = time.time()
    for set_name in args.sets or list(split):
        spec = split[set_name]
        if spec == "real":
            scene, quads, names, gt = real_scene(set_name, args.per_set)
        else:
            scene, quads, names = scene_groups(set_name, spec, args.work, args.per_set)
            gt = load_ground_truth(scene)
        cache = Cache(args.cache / set_name)
        resize = 1024 if spec is None else None  # the real photo sets: their stored size
        kp = args.keypoints
        feats: dict[int, dict] = {}
        stats = {k: {"err": [], "correct": 0, "total": 0, "stop": []} for k in methods}
        track_counts = np.zeros(2, np.int64)  # correct, total observation pairs in tracks
        for quad in quads:
            for k in quad:
                if k not in feats:
                    image = scene / "images" / names[k]
                    feats[k] = cache.get(
                        f"feats-{kp}-{names[k]}",
                        lambda im=image, r=resize: extract_image(extractor, read_image(im), r),
                    )
            target, sources = quad[0], quad[1:]
            qkey = "-".join(map(str, quad))
            g = [gt[names[k]] for k in quad]
            cams = [camera(x) for x in g]
            src_feats = [feats[k] for k in sources]

            def compute_tracks(src_feats=src_feats, cams=cams):
                ids, _ = connect_group(src_feats, pair_matcher, cams[1:])
                return {f"t{k}": t for k, t in enumerate(ids)}

            cached = cache.get(f"tracks-s{DEFAULT_MIN_TRACK_SCORE}-{kp}-{qkey}", compute_tracks)
            tracks = [cached[f"t{k}"] for k in range(len(sources))]
            results = {}
            for key, model in lightglue.items():
                z = cache.get(
                    f"lightglue-{key}-{kp}-{qkey}",
                    lambda model=model, src=src_feats, tgt=feats[target]: pairs_as_arrays(
                        [match_pair(model, f, tgt) for f in src]
                    ),
                )
                results[f"LightGlue {key}"] = ([z[f"m{s}"] for s in range(len(sources))], None)
            for v, model in variants.items():
                results[f"CoMatcher {v}"] = comatcher_matches(
                    model, feats[target], src_feats, tracks
                )
            depth_t = g[0]["depth"]() if g[0]["depth"] else None
            # each depth map is read once per quadruplet, for the tracks and every method
            src_depths = None if depth_t is None else [x["depth"]() for x in g[1:]]
            track_counts += track_precision(tracks, src_feats, g[1:], src_depths)
            for method, (pair_matches, stop) in results.items():
                if stop is not None:
                    stats[method]["stop"].append(stop)
                for s, matches in enumerate(pair_matches):
                    f0, f1, g0 = src_feats[s], feats[target], g[s + 1]
                    pair_inputs = (cams[s + 1], f0["keypoints"], cams[0], f1["keypoints"], matches)
                    stats[method]["err"].append(
                        [pose_error(verify_pair(*pair_inputs, 4.0, r), g0, g[0]) for r in seeds]
                    )
                    depths = None if depth_t is None else (src_depths[s], depth_t)
                    ok = correct_matches(
                        f0["keypoints"][matches[:, 0]],
                        f1["keypoints"][matches[:, 1]],
                        g0,
                        g[0],
                        depths,
                    )
                    stats[method]["correct"] += int(ok.sum())
                    stats[method]["total"] += len(matches)
        aucs = {method: pose_auc(np.ravel(st["err"])) for method, st in stats.items()}
        track_prec = 100 * track_counts[0] / max(track_counts[1], 1)
        for method, st in stats.items():
            full = method == "LightGlue full" or (
                method.startswith("CoMatcher")
                and variants[method.removeprefix("CoMatcher ")].conf["depth_confidence"] <= 0
            )
            ref_method = "LightGlue full" if full else "LightGlue adaptive"
            ref = aucs[ref_method][0]
            prec = 100 * st["correct"] / max(st["total"], 1)
            pairs = len(st["err"])
            stop = f"{np.mean(st['stop']):.1f}" if st["stop"] else "-"
            delta = ""
            if not method.startswith("LightGlue"):
                se = paired_delta_se(np.array(st["err"]), np.array(stats[ref_method]["err"]))
                delta = f"{aucs[method][0] - ref:+.2f} ± {se:.2f}"
            rows.append(
                (
                    set_name,
                    len(quads),
                    method,
                    *aucs[method],
                    delta,
                    prec,
                    st["total"] / pairs,
                    stop,
                    track_prec,
                )
            )
        print(
            f"{set_name}: {len(quads)} quadruplets, tracks {track_prec:.1f}% correct "
            f"({track_counts[1]} observation pairs), {time.time() - start:.0f} s",
            flush=True,
        )
    print(
        f"\nsplit {args.split}, DISK {args.keypoints} points, RANSAC seeds {seeds}; CoMatcher "
        "rows as configured (untrained, zero gates, unless mv_weights names a file); stop: mean "
        "layers run per pass; Δ ± its standard error over the pairs"
    )
    print(
        "| set | quads | method | AUC@5 | AUC@10 | AUC@20 | ΔAUC@5 vs LightGlue same depth | "
        "precision % | matches/pair | stop | tracks correct % |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for set_name, nq, method, a5, a10, a20, delta, prec, cnt, stop, tprec in rows:
        print(
            f"| {set_name} | {nq} | {method} | {a5:.1f} | {a10:.1f} | {a20:.1f} | {delta} | "
            f"{prec:.1f} | {cnt:.0f} | {stop} | {tprec:.1f} |"
        )


if __name__ == "__main__":
    main()
