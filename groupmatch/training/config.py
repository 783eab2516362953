"""The training configuration: ``default_config`` merged with a YAML file and overrides."""

from __future__ import annotations

import copy
import difflib
from pathlib import Path

import yaml

from ..errors import GroupmatchError

default_config = {
    "data": {
        "root": "out/training/data",
        "size": [320, 240],
        "images_per_scene": 16,
        "presets": ["occluded", "repetitive"],
        "textures": "../shared/datasets/textures",  # beside the project root
        "val_texture_split": 240,
        "train_scenes": 16,
        "train_seed": 1000,
        "val_scenes": 6,
        "val_seed": 900000,
        "num_sources": [3, 4],
        "overlap": [0.15, 0.65],
        "overlap_kind": "pixel",  # pixel | covisibility (gt/covisibility.npy, D2-Net's)
        "groups_per_target": 1,
        "features": {"type": "disk", "max_keypoints": 512, "resize_max": None},
        "max_keypoints": 256,  # per image in training and validation (best DISK scores)
        "tracks": "true_matches",
        # share of training groups from each source: 3D synthetic scenes, homographies of photos
        "mix": {"synthetic": 1.0, "homography": 0.0},
        "homography": {},  # groupmatch.training.homography.default_homography, train/val_photos
        "real": {},  # groupmatch.training.real.default_real: scenes of each split, label settings
    },
    "model": {
        "multiview": True,
        "geometric": True,
        "correlation": True,
        "train_trunk": False,
        "train_confidence": True,  # CoMatcher's own confidence heads (the BCE term)
        "layers": None,  # layers whose Source/Target Cross train (None: all; e.g. [-3, -2, -1])
        "source_window": 0,  # 0: Source Cross over all points (the paper's); K: K around each mate
        "init": None,  # a multi-view file to start from (e.g. the shipped one); None: zero gates
    },
    "optim": {
        "lr": 3.0e-4,
        "gate_lr_scale": 10.0,
        "weight_decay": 0.0,
        "grad_clip": 1.0,
        "steps": 600,
        "warmup": 20,
        "min_lr_factor": 0.1,
        "alpha": 1.0,
        "deep_supervision": True,
        "batch_groups": 1,  # groups per step (their gradients accumulate)
        # weight of a look-alike source's pair (data.real.lookalikes) in its group's loss
        "lookalike_weight": 1.0,
    },
    "train": {
        "out_dir": "out/training/run",
        "seed": 0,
        "num_threads": None,
        "checkpoint_every": 50,
        "val_every": 200,
        "val_groups": 24,  # per kind: one number, or {kind: number or None (all)}
        "score_kinds": None,  # validation kinds whose mean AUC@5 picks the best file (None: all)
        "log_every": 10,
        "log": "log.jsonl",
        "device": "cpu",  # cpu | cuda | auto
    },
}


# settings a config gives whole: a mix names every source it draws from, so {real: 1.0} is
# real groups only, not real added to the default's synthetic share
WHOLE = ("mix",)


def _merge(base: dict, new: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in (new or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k not in WHOLE:
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def load_config(path: Path | str, overrides: dict | None = None) -> dict:
    """``default_config`` updated with the YAML file and then ``overrides`` (nested dicts)."""
    path = Path(path)
    if not path.is_file():
        raise GroupmatchError(f"Training config {path} does not exist.")
    user = yaml.safe_load(path.read_text()) or {}
    check_settings(user, path)
    return _merge(_merge(default_config, user), overrides or {})


def check_settings(user: dict, path: Path | str) -> None:
    """A section or setting the training does not know (a typo would otherwise leave the
    default in place without a word) is a GroupmatchError naming it, with the nearest known
    one."""
    from .homography import default_homography
    from .model import MODEL_KEYS
    from .real import default_real

    unknown = set(user) - set(default_config)
    if unknown:
        raise GroupmatchError(
            f"Unknown sections in {path}: {', '.join(sorted(unknown))} "
            f"(expected {', '.join(default_config)})."
        )

    data = user.get("data") if isinstance(user.get("data"), dict) else {}
    sections = [(name, user[name], set(defaults)) for name, defaults in default_config.items()
                if isinstance(user.get(name), dict)]  # fmt: skip
    sections += [
        (f"data.{name}", data[name], set(defaults))
        for name, defaults in (("real", default_real), ("homography", default_homography))
        if isinstance(data.get(name), dict)
    ]
    for where, given, known in sections:
        known |= set(MODEL_KEYS) if where == "model" else set()
        for key in sorted(set(given) - known):
            near = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f"did you mean {near[0]}?" if near else f"known: {', '.join(sorted(known))}"
            raise GroupmatchError(f"{path}: unknown setting {where}.{key} ({hint})")


__all__ = ["check_settings", "default_config", "load_config"]
