"""The training configuration: ``default_config`` merged with a YAML file and overrides."""

from __future__ import annotations

import copy
import difflib
from dataclasses import fields
from pathlib import Path

from ..config import Config, number_as_text, read_config_file
from ..errors import GroupmatchError

# CoMatcher's own settings a training config's model section may also give
MODEL_KEYS = (
    "multiview",
    "geometric",
    "correlation",
    "theta",
    "source_window",
    "filter_threshold",
    "flash",
)

# the kinds of training group (records.py builds them)
KINDS = ("synthetic", "homography", "real")

# data.real: the real scenes (real.py)
default_real = {
    "datasets": "../shared/datasets/real",  # beside the project root
    "cache": "out/real",  # per scene: feature files, reference.h5, groups.pt
    "train_scenes": [],
    "val_scenes": [],
    "features": {"type": "disk", "max_keypoints": 2048, "resize_max": None},
    "reference": {},  # groupmatch.reference.default_reference
    "colmap": {},  # per scene without gt/: groupmatch.reference.default_colmap
    "depth_px": 2.0,
    "match_px": 3.0,
    "unmatched_px": 5.0,
    "depth_margin": 1.5,  # depth bounds: the 1st-99th percentile of the image's points, widened
    "segment_samples": 64,
    "max_stretch": 2.0,
    # the occlusion rule (None: off, as version 3 was labelled): hidden when the view's points
    # around the projection are nearer than its depth by this factor
    "occlusion_ratio": None,
    "occlusion_px": 8.0,
    # groups with look-alike sources (records.lookalike_groups), at most this many a scene
    # beyond max_groups (0: none, as version 3), from the pairs the pipeline's overlap stage
    # (retrieval.run on the scene's features, kept in <cache>/<scene>/overlap) would match
    "lookalikes": 0,
    "lookalike_max_covisibility": 0.02,
    # in training, a look-alike source's ignored keypoints (and the target's, against it) count
    # as unmatched: the pair shares almost no points, and the labels reach only the few
    # keypoints with a reference depth (batching.group_batch; the caches do not change)
    "lookalike_negatives": False,
    "no_epipolar_scenes": [],  # only the point rule labels unmatched (a moving background)
    "groups_per_target": 1,
    # At most this many groups per scene, drawn evenly: a 184-photo scene does not outweigh a
    # 29-photo one, and its labels (LightGlue on every source pair) stay within an hour on a CPU.
    "max_groups": None,
    "seed": 7000,
}

# data.homography: warped photos (homography.py)
default_homography = {
    "size": [480, 320],  # view (width, height)
    "views": 5,  # per photo: each is the target of one group
    "scale": [0.45, 1.0],  # side of the crop over the photo's (smaller is a zoom-in)
    "rotation": 30.0,  # degrees, uniform in +-
    "perspective": 0.25,  # corner jitter over the crop's side
    "brightness": 0.25,
    "contrast": [0.7, 1.3],
    "gamma": [0.7, 1.4],
    "noise": 6.0,  # largest Gaussian noise sigma, grey levels
    "blur": 1.5,  # largest Gaussian blur sigma, pixels
    "min_matches": 30,  # true matches a source needs with the target
    "train_photos": None,  # photos of each split that give a scene (None: all)
    "val_photos": None,
    "seed": 5000,  # of the first training photo's warps (validation: + 100000)
    "features": None,  # None: data.features
}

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
        "homography": {},  # default_homography above, train/val_photos
        "real": {},  # default_real above: scenes of each split, label settings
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
        # weight of the distillation term: on the keypoints the labels ignore, pairwise
        # LightGlue's own matches and unmatched points as labels (losses.distillation_labels);
        # 0: off (versions 1-4)
        "distill_weight": 0.0,
        # the kinds of group it applies to: the real groups' labels are sparse (reference
        # points); the synthetic and homography labels are exact nearly everywhere, and their
        # few ignored keypoints are ambiguous ones, not unlabelled ones
        "distill_kinds": ["real"],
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
    user = read_config_file(path, "training config")
    check_settings(user, path)
    conf = _merge(_merge(default_config, user), overrides or {})
    check_values(conf, path)
    return conf


def check_settings(user: dict, path: Path | str) -> None:
    """A section or setting the training does not know (a typo would otherwise leave the
    default in place without a word) is a GroupmatchError naming it, with the nearest known
    one."""
    unknown = set(user) - set(default_config)
    if unknown == set(user) and unknown <= {f.name for f in fields(Config)}:
        raise GroupmatchError(
            f"{path} is a pipeline config ({', '.join(user)}): pass it to groupmatch reconstruct "
            "--config, or give train a training config (configs/train_comatcher_real.yaml)"
        )
    if unknown:
        raise GroupmatchError(
            f"Unknown sections in {path}: {', '.join(sorted(unknown))} "
            f"(expected {', '.join(default_config)})."
        )

    for where, given, defaults in _sections(user, path):
        known = set(defaults) | (set(MODEL_KEYS) if where == "model" else set())
        for key in sorted(set(given) - known):
            near = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f"did you mean {near[0]}?" if near else f"known: {', '.join(sorted(known))}"
            raise GroupmatchError(f"{path}: unknown setting {where}.{key} ({hint})")


def _sections(conf: dict, path: Path | str) -> list[tuple[str, dict, dict]]:
    """(name, given settings, defaults) of each section a config holds; a section that is not
    a mapping is a GroupmatchError."""
    out = []
    for name, defaults in default_config.items():
        out.append((name, conf.get(name), defaults))
    data = conf.get("data")
    for name, defaults in (("real", default_real), ("homography", default_homography)):
        out.append((f"data.{name}", data.get(name) if isinstance(data, dict) else None, defaults))
    for where, given, _ in out:
        if given is not None and not isinstance(given, dict):
            raise GroupmatchError(
                f"{path}: {where} must be a mapping of its settings ({where.split('.')[-1]}: "
                f"{{key: value, ...}}), got {given!r}"
            )
    return [(where, given, defaults) for where, given, defaults in out if given]


# settings that take another type than their default's, and the least value of some
OTHER_TYPES = {"train.val_groups": (int, dict)}
AT_LEAST = {
    "optim.steps": 0, "optim.batch_groups": 1, "optim.warmup": 0, "optim.lookalike_weight": 0,
    "optim.distill_weight": 0,
    "optim.lr": 0, "train.checkpoint_every": 1, "train.log_every": 1, "train.val_every": 0,
    "data.max_keypoints": 1, "data.images_per_scene": 2,
}  # fmt: skip


def _allowed_types(default) -> tuple[type, ...]:
    if isinstance(default, bool):
        return (bool,)
    if isinstance(default, float):
        return (int, float)
    return (list,) if isinstance(default, tuple) else (type(default),)


def check_values(conf: dict, path: Path | str) -> None:
    """Each setting of the merged config has its default's type (None is taken: it means
    off or all where a setting allows it) and the least values of ``AT_LEAST``; a
    GroupmatchError names the first that does not."""
    for where, given, defaults in _sections(conf, path):
        for key, value in given.items():
            name, default = f"{where}.{key}", defaults.get(key)
            if value is None or (default is None and name not in OTHER_TYPES):
                continue
            allowed = OTHER_TYPES.get(name) or _allowed_types(default)
            if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
                names = " or ".join(t.__name__ for t in allowed)
                hint = number_as_text(value, allowed)
                raise GroupmatchError(f"{path}: {name} must be {names}, got {value!r}{hint}")
            least = AT_LEAST.get(name)
            if least is not None and isinstance(value, int | float) and not value >= least:
                raise GroupmatchError(f"{path}: {name} must be at least {least}, got {value!r}")
    check_distill_kinds(conf, path)


def check_distill_kinds(conf: dict, path: Path | str) -> None:
    """``optim.distill_kinds`` names kinds of group, and with the distillation on at least one
    that ``data.mix`` draws."""
    kinds = list(conf["optim"]["distill_kinds"] or ())
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise GroupmatchError(
            f"{path}: optim.distill_kinds: unknown kind {unknown[0]!r} "
            f"(expected {', '.join(KINDS)})"
        )
    drawn = [k for k, share in (conf["data"]["mix"] or {}).items() if share]
    if conf["optim"]["distill_weight"] and not set(kinds) & set(drawn):
        raise GroupmatchError(
            f"{path}: optim.distill_kinds ({', '.join(kinds) or 'none'}) names no kind of group "
            f"that data.mix draws ({', '.join(drawn)}): the distillation would never act"
        )


__all__ = ["check_settings", "check_values", "default_config", "load_config"]
