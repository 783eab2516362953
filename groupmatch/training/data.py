"""Training data: multi-view groups on synthetic scenes with labels from depth and poses.

Each scene (``groupmatch.synthetic.synthesize``) gets, once, its DISK features
(``features.h5``) and a label cache ``groups.pt`` (loadable with ``weights_only=True``)::

    names        image names, in camera order
    K            (3, 3) float64 intrinsics; R (N, 3, 3), t (N, 3) cam_from_world poses
    features     per image: keypoints (N_i, 2) COLMAP pixels, descriptors (N_i, D),
                 image_size (2,)
    groups       per group: target (int), sources (list of int),
                 labels0 per source (N_s,) long: target keypoint, -1 unmatched, -2 ignored
                 labels1 per source (N_t,) long: source keypoint, -1 unmatched, -2 ignored
                 track_ids per source (N_s,) long: intra-group track of each keypoint or -1

Labels are :func:`groupmatch.synthetic.geometry.true_matches` (mutual nearest reprojection
< 3 px is a match, > 5 px or occluded is unmatched, the rest ignored). Intra-group tracks come
from the true matches among the sources (exact and cheap, unlike LightGlue's tracks at inference).
"""

from __future__ import annotations

import functools
import io
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import GroupmatchError
from ..features import extract
from ..io import atomic_write, read_features
from ..models.comatcher import group_inputs
from ..synthetic import synthesize
from ..synthetic.geometry import load_ground_truth, true_matches
from ..synthetic.textures import list_photos
from ..tracks import build_tracks

CACHE = "groups.pt"


def texture_splits(textures: Path, out: Path, split: int) -> dict[str, Path]:
    """Folders of links to disjoint texture photos: ``train`` (bsds500 photos [0, split)) and
    ``val`` (the remaining bsds500 photos and misc)."""
    bsds = list_photos(Path(textures) / "bsds500")
    misc = list_photos(Path(textures) / "misc") if (Path(textures) / "misc").is_dir() else []
    folders = {"train": bsds[:split], "val": bsds[split:] + misc}
    out_dirs = {}
    for split_name, photos in folders.items():
        folder = Path(out) / f"textures_{split_name}"
        folder.mkdir(parents=True, exist_ok=True)
        for p in photos:
            link = folder / f"{p.parent.name}_{p.name}"
            if not link.exists():
                link.symlink_to(p.resolve())
        out_dirs[split_name] = folder
    return out_dirs


def scene_specs(conf: dict, split: str) -> list[dict]:
    """The scenes of a split: name, seed and preset (presets alternate)."""
    n, seed0 = conf[f"{split}_scenes"], conf[f"{split}_seed"]
    presets = conf["presets"]
    return [
        {"name": f"{split}_{k:03d}", "seed": seed0 + k, "preset": presets[k % len(presets)]}
        for k in range(n)
    ]


def label_vectors(
    matches: np.ndarray, unmatched0: np.ndarray, unmatched1: np.ndarray, n0: int, n1: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-keypoint labels (n0,), (n1,) int64: the matched index in the other image, -1 for
    unmatched, -2 for ignored."""
    lab0, lab1 = np.full(n0, -2, np.int64), np.full(n1, -2, np.int64)
    lab0[unmatched0], lab1[unmatched1] = -1, -1
    lab0[matches[:, 0]], lab1[matches[:, 1]] = matches[:, 1], matches[:, 0]
    return lab0, lab1


def pick_groups(
    overlap: np.ndarray,
    rng: np.random.Generator,
    num_sources: tuple[int, int],
    bounds: tuple[float, float],
    per_target: int = 1,
) -> list[tuple[int, list[int]]]:
    """Groups (target, sources): sources whose mutual overlap with the target
    (min of O[t, s] and O[s, t]) lies in ``bounds``, M drawn from ``num_sources`` (inclusive)."""
    n = len(overlap)
    mutual = np.minimum(overlap, overlap.T)
    groups = []
    for t in range(n):
        cand = [s for s in range(n) if s != t and bounds[0] <= mutual[t, s] <= bounds[1]]
        for _ in range(per_target):
            m = int(rng.integers(num_sources[0], num_sources[1] + 1))
            if len(cand) < m:
                break
            groups.append((t, sorted(int(s) for s in rng.choice(cand, m, replace=False))))
    return groups


def _pair_labels(gt, names, depths, feats, i, j):
    a, b = gt[names[i]], gt[names[j]]
    return true_matches(
        feats[i]["keypoints"],
        feats[j]["keypoints"],
        depths[i],
        a["K"],
        a["R"],
        a["t"],
        b["K"],
        b["R"],
        b["t"],
        depths[j],
    )


def label_group(
    feats: list[dict], target: int, sources: list[int], labels, source_tracks=None
) -> dict:
    """One cached group: labels of each source against the target and the sources' tracks.
    ``labels(i, j)`` gives (matches, unmatched_i, unmatched_j); ``source_tracks(sources)`` the
    sources' track ids (None: tracks of the true matches among the sources)."""
    lab0s, lab1s = [], []
    n_t = len(feats[target]["keypoints"])
    for s in sources:
        mt, u0, u1 = labels(s, target)
        l0, l1 = label_vectors(mt, u0, u1, len(feats[s]["keypoints"]), n_t)
        lab0s.append(torch.from_numpy(l0))
        lab1s.append(torch.from_numpy(l1))
    m = len(sources)
    if source_tracks is None:
        src_matches = {
            (a, b): labels(sources[a], sources[b])[0] for a in range(m) for b in range(a + 1, m)
        }
        track_ids = build_tracks([len(feats[s]["keypoints"]) for s in sources], src_matches)
    else:
        track_ids = source_tracks(sources)
    return {
        "target": target,
        "sources": list(sources),
        "labels0": lab0s,
        "labels1": lab1s,
        "track_ids": [torch.from_numpy(x) for x in track_ids],
    }


def save_atomic(data: dict, path: Path) -> Path:
    """``torch.save`` of tensors and plain containers (label caches, checkpoints, weights)
    through ``io.atomic_write``: a failure leaves no half-written file."""
    buffer = io.BytesIO()
    torch.save(data, buffer)
    return atomic_write(path, buffer.getvalue())


def feature_record(f: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The tensors of an ``io.read_features`` dict that a label cache keeps."""
    keys = ("keypoints", "descriptors", "image_size", "scores")
    return {k: torch.from_numpy(np.asarray(f[k])) for k in keys}


def inference_tracks(feats: list[dict], K: np.ndarray):
    """``source_tracks`` for :func:`label_group` built as inference builds them (connecting's
    LightGlue, verification and score threshold), with the true intrinsics ``K``."""
    from ..connecting import connect_group
    from ..matching import LightGlueMatcher
    from .metrics import pinhole_camera

    matcher = LightGlueMatcher({}, device="cpu")

    def source_tracks(sources: list[int]) -> list[np.ndarray]:
        members = [feats[s] for s in sources]
        cameras = [pinhole_camera(K, f["image_size"]) for f in members]
        return connect_group(members, matcher, cameras)[0]

    return source_tracks


def build_scene(scene_dir: Path, spec: dict, conf: dict, textures: Path) -> Path:
    """Render a scene, extract its features and write its label cache (each step skipped when
    already done, so an interrupted build resumes). Returns the cache path."""
    scene_dir = Path(scene_dir)
    cache = scene_dir / CACHE
    if cache.is_file():
        return cache
    n_img = conf["images_per_scene"]
    if not (scene_dir / "gt" / "overlap.npy").is_file():
        synthesize(scene_dir, n_img, spec["seed"], spec["preset"], textures, tuple(conf["size"]))
    fconf = dict(conf["features"])
    names = sorted(p.name for p in (scene_dir / "images").glob("*.png"))
    extract(scene_dir / "images", scene_dir / "features.h5", fconf, names, progress=False)
    feats = [read_features(scene_dir / "features.h5", n) for n in names]
    gt = load_ground_truth(scene_dir)
    depths = [gt[n]["depth"]() for n in names]
    # the band of data.overlap on the dense pixel overlap, or on the D2-Net co-visibility that
    # the pipeline's overlap estimates and grouping reads
    kind = conf.get("overlap_kind", "pixel")
    if kind not in ("pixel", "covisibility"):
        raise GroupmatchError(f"data.overlap_kind must be pixel or covisibility, not {kind}")
    overlap = np.load(scene_dir / "gt" / ("overlap.npy" if kind == "pixel" else "covisibility.npy"))
    rng = np.random.default_rng(spec["seed"])
    groups = pick_groups(
        overlap, rng, tuple(conf["num_sources"]), tuple(conf["overlap"]), conf["groups_per_target"]
    )

    @functools.cache
    def labels(i, j):
        return _pair_labels(gt, names, depths, feats, i, j)

    source_tracks, mode = None, conf.get("tracks", "true_matches")
    if mode == "lightglue":
        source_tracks = inference_tracks(feats, gt[names[0]]["K"])
    elif mode != "true_matches":
        raise GroupmatchError(f"data.tracks must be true_matches or lightglue, not {mode}")
    out_groups = [label_group(feats, t, s, labels, source_tracks) for t, s in groups]
    data = {
        "names": names,
        "K": torch.from_numpy(gt[names[0]]["K"]),
        "R": torch.from_numpy(np.stack([gt[n]["R"] for n in names])),
        "t": torch.from_numpy(np.stack([gt[n]["t"] for n in names])),
        "features": [feature_record(f) for f in feats],
        "groups": out_groups,
    }
    return save_atomic(data, cache)


def build_split(conf: dict, split: str, progress: bool = True) -> list[Path]:
    """Build (or reuse) every scene of ``split`` ("train" or "val"); returns the cache paths.
    Photo textures from disjoint photo sets per split, procedural ones if ``textures`` is null."""
    root = Path(conf["root"])
    tex = None  # procedural textures
    if conf["textures"]:
        tex = texture_splits(Path(conf["textures"]), root, conf["val_texture_split"])[split]
    specs = scene_specs(conf, split)
    out = []
    for k, spec in enumerate(specs):
        out.append(build_scene(root / spec["name"], spec, conf, tex))
        if progress:
            print(f"[{split}] {k + 1}/{len(specs)} {spec['name']} done", flush=True)
    return out


def split_photos(conf: dict, split: str) -> list[Path]:
    """The photos of a split (:func:`texture_splits`, sorted): bsds500 [0, val_texture_split)
    train, the rest and misc validation."""
    folder = texture_splits(Path(conf["textures"]), Path(conf["root"]), conf["val_texture_split"])
    return sorted(folder[split].iterdir())


def build_homography_split(conf: dict, split: str, progress: bool = True) -> list[Path]:
    """Build (or reuse) the homography scenes of ``split``: one per photo, the first
    ``homography.{split}_photos`` of the split's photos (null: all). Returns the cache paths."""
    from .homography import build_photo_scene, default_homography

    hconf = {**default_homography, **(conf.get("homography") or {})}
    if not conf["textures"]:
        raise GroupmatchError("Homography groups need photos: set data.textures.")
    photos = split_photos(conf, split)
    count = hconf.get(f"{split}_photos")
    photos = photos if count is None else photos[: int(count)]
    features = dict(hconf.get("features") or conf["features"])
    root = Path(conf["root"]) / f"homography_{split}"
    seed0 = int(hconf.get("seed", 5000)) + (0 if split == "train" else 100000)
    out = []
    for k, photo in enumerate(photos):
        out.append(build_photo_scene(root / f"{k:04d}", photo, seed0 + k, conf, hconf, features))
        if progress and ((k + 1) % 20 == 0 or k + 1 == len(photos)):
            print(f"[homography {split}] {k + 1}/{len(photos)} done", flush=True)
    return out


def load_scene(path: Path) -> dict:
    """A label cache written by :func:`build_scene`."""
    scene = torch.load(path, weights_only=True)
    if "scores" not in scene["features"][0]:  # caches from before scores were stored
        for name, f in zip(scene["names"], scene["features"], strict=True):
            f["scores"] = torch.from_numpy(
                read_features(Path(path).parent / "features.h5", name)["scores"]
            )
    return scene


def _numpy_feats(f: dict, keep: np.ndarray | None) -> dict[str, np.ndarray]:
    out = {k: v.numpy() for k, v in f.items() if k != "scores"}
    if keep is not None:
        out["keypoints"], out["descriptors"] = out["keypoints"][keep], out["descriptors"][keep]
    return out


def top_keypoints(scores: torch.Tensor, max_keypoints: int | None) -> np.ndarray | None:
    """Indices (in order) of the ``max_keypoints`` highest-scoring keypoints, None for all."""
    if max_keypoints is None or len(scores) <= max_keypoints:
        return None
    return np.sort(np.argsort(-scores.numpy(), kind="stable")[:max_keypoints])


def _remap(labels: np.ndarray, keep: np.ndarray | None, keep_other: np.ndarray | None, n_other):
    """Labels of the kept points into the kept points of the other image; a match whose
    partner was dropped becomes ignored (-2): the point is visible, just not detected."""
    lab = labels if keep is None else labels[keep]
    if keep_other is None:
        return lab
    inv = np.full(n_other, -1, np.int64)
    inv[keep_other] = np.arange(len(keep_other))
    mapped = np.where(lab >= 0, inv[lab.clip(min=0)], lab)
    return np.where((lab >= 0) & (mapped < 0), -2, mapped)


def group_batch(
    scene: dict, group: dict, max_keypoints: int | None = None
) -> dict[str, torch.Tensor]:
    """CoMatcher inputs of one group plus its labels, padded like the inputs:
    ``labels0`` (M, N) long (-2 on padding), ``labels1`` (M, T) long. With ``max_keypoints``
    each image keeps only its highest-scoring keypoints (labels and tracks follow)."""
    feats = scene["features"]
    t_idx = group["target"]
    keep_t = top_keypoints(feats[t_idx]["scores"], max_keypoints)
    keep_s = [top_keypoints(feats[s]["scores"], max_keypoints) for s in group["sources"]]
    n_t = len(feats[t_idx]["keypoints"])
    target = _numpy_feats(feats[t_idx], keep_t)
    sources = [_numpy_feats(feats[s], k) for s, k in zip(group["sources"], keep_s, strict=True)]
    tracks = [
        t.numpy() if k is None else t.numpy()[k]
        for t, k in zip(group["track_ids"], keep_s, strict=True)
    ]
    data = group_inputs(target, sources, tracks)
    m, n = data["keypoints_s"].shape[:2]
    labels0 = torch.full((m, n), -2, dtype=torch.long)
    labels1 = []
    for k, s in enumerate(group["sources"]):
        lab0 = _remap(group["labels0"][k].numpy(), keep_s[k], keep_t, n_t)
        labels0[k, : len(lab0)] = torch.from_numpy(lab0)
        n_s = len(feats[s]["keypoints"])
        labels1.append(
            torch.from_numpy(_remap(group["labels1"][k].numpy(), keep_t, keep_s[k], n_s))
        )
    data["labels0"] = labels0
    data["labels1"] = torch.stack(labels1)
    return data


def data_stats(scenes: list[dict]) -> dict:
    """Counts for the model card: scenes, images, groups, mean keypoints and labels per pair."""
    groups = [g for s in scenes for g in s["groups"]]
    pos = [int((lab >= 0).sum()) for g in groups for lab in g["labels0"]]
    neg = [int((lab == -1).sum()) for g in groups for lab in g["labels0"]]
    tracked = [float((t >= 0).float().mean()) for g in groups for t in g["track_ids"]]
    kpts = [len(f["keypoints"]) for s in scenes for f in s["features"]]
    return {
        "scenes": len(scenes),
        "images": len(kpts),
        "groups": len(groups),
        "pairs": len(pos),
        "mean_keypoints": float(np.mean(kpts)) if kpts else 0.0,
        "mean_true_matches": float(np.mean(pos)) if pos else 0.0,
        "mean_unmatched": float(np.mean(neg)) if neg else 0.0,
        "mean_tracked_fraction": float(np.mean(tracked)) if tracked else 0.0,
    }


if __name__ == "__main__":  # python -m groupmatch.training.data CONFIG [train|val ...]
    import sys

    from .train import load_config

    torch.set_num_threads(int(os.environ.get("GM_THREADS", "1")))
    dconf = load_config(sys.argv[1])["data"]
    for name in sys.argv[2:] or ["val", "train"]:
        if dconf["mix"].get("synthetic", 0) > 0:
            build_split(dconf, name)
        if dconf["mix"].get("homography", 0) > 0:
            build_homography_split(dconf, name)
