"""Training source: multi-view groups on 3D synthetic scenes with labels from depth and poses.

Each scene (``groupmatch.synthetic.synthesize``) gets, once, its DISK features
(``features.h5``) and a label cache ``groups.pt`` in :mod:`.records`' layout (``kind``
"synthetic", images in camera order, ``K`` the shared intrinsics, ``R`` and ``t``).

Labels are :func:`groupmatch.synthetic.geometry.true_matches` (mutual nearest reprojection
< 3 px is a match, > 5 px or occluded is unmatched, the rest ignored). Intra-group tracks come
from the true matches among the sources (exact and cheap, unlike LightGlue's tracks at inference).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from ..errors import GroupmatchError
from ..features import extract
from ..io import read_features
from ..synthetic import synthesize
from ..synthetic.geometry import load_ground_truth, true_matches
from ..synthetic.textures import list_photos
from .records import (
    CACHE,
    feature_record,
    inference_tracks,
    label_group,
    pick_groups,
    pinhole_camera,
    save_atomic,
)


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
        K = gt[names[0]]["K"]
        source_tracks = inference_tracks(feats, [pinhole_camera(K, f["image_size"]) for f in feats])
    elif mode != "true_matches":
        raise GroupmatchError(f"data.tracks must be true_matches or lightglue, not {mode}")
    out_groups = [label_group(feats, t, s, labels, source_tracks) for t, s in groups]
    data = {
        "kind": "synthetic",
        "names": names,
        "K": torch.from_numpy(gt[names[0]]["K"]),
        "R": torch.from_numpy(np.stack([gt[n]["R"] for n in names])),
        "t": torch.from_numpy(np.stack([gt[n]["t"] for n in names])),
        "features": [feature_record(f) for f in feats],
        "groups": out_groups,
    }
    return save_atomic(data, cache)


def build_split(conf: dict, split: str, progress: bool = True) -> list[Path]:
    """Build (or reuse) every 3D synthetic scene of ``split`` ("train" or "val"); returns the
    cache paths.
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
