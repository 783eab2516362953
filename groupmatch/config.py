"""One typed configuration for the whole pipeline: dataclass defaults, YAML presets, flag overrides.

A YAML preset holds a subset of the sections and keys below; unknown keys and wrong types are
errors that list the valid keys. The effective configuration is saved as ``OUT/config.yaml``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import yaml

from .errors import GroupmatchError

# Each extractor's keypoints per image when features.max_keypoints is None (its default_conf).
DEFAULT_MAX_KEYPOINTS = {"disk": 2048, "sift": 8192}
# The checkpoints this project trained and ships, and the CoMatcher file the pipeline loads when
# matcher.weights is None (docs/MODEL_CARD.md); matcher.weights "untrained" loads none.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
COMATCHER_WEIGHTS = "comatcher_disk.pt"
UNTRAINED = "untrained"


@dataclass
class FeaturesConfig:
    type: str = "disk"  # disk | sift
    max_keypoints: int | None = None  # None: the extractor's default, DEFAULT_MAX_KEYPOINTS
    resize_max: int = 1600


@dataclass
class PairsConfig:
    mode: str = "retrieval"  # retrieval | exhaustive | sequential | file
    file: str | None = None  # mode file: hloc's "name0 name1" list of the pairs to match
    # mode sequential (video frames, in name order): each frame with its next `window` frames,
    # and with its `loop_candidates` most similar frames beyond them (loop closures)
    window: int = 10
    loop_candidates: int = 5
    min_overlap: float = 0.1
    top_k: int = 20
    overlap: str | None = None  # a user's co-visibility (.npy, N x N) instead of the estimate
    overlap_names: str | None = None  # its rows' image names, one a line (default: images.txt)


@dataclass
class GroupingConfig:
    theta_min: float = 0.3
    theta_max: float = 0.7
    max_size: int = 4
    score_norm: str = "group"  # group | degree
    require_covisible: bool = True  # every two members of a group co-visible (Algorithm 1)


@dataclass
class MatcherConfig:
    type: str = "comatcher"  # comatcher | lightglue | nn
    ratio_test: float | None = None  # nn: Lowe's ratio; None means 0.8 for SIFT, off for DISK
    filter_threshold: float = 0.1  # learned matchers: minimum match score
    # another checkpoint; CoMatcher: None, the trained file that ships; "untrained", zero gates
    weights: str | None = None
    batch_size: int = 8
    # CoMatcher: the multi-view correlation (a source point's attention to the target where it is
    # unsure, steered by its track mates). On with the shipped file, version 3 (fine-tuned on
    # real photos): with it the file is ahead of LightGlue in SfM on both real validation
    # scenes, without it 1.22 AUC@5 behind on kangaroo (docs/MODEL_CARD.md). Version 2 shipped
    # with it off (2026-12-18 to 2026-12-21).
    correlation: bool = True
    # CoMatcher: Target Cross (the pass's copies of the target exchange features); off, each
    # source-target pair keeps its own target features
    target_cross: bool = True
    # CoMatcher: a pass pair the overlap stage estimates as co-visible and left with fewer
    # matches than this is matched again on its own by LightGlue and keeps the result with more
    # matches (0: off; groupwise.rematch_weak_pairs, groupwise.pass_pairs).
    # Off: on the tuning scenes, before the gate, it gained -0.15 to +0.28 AUC@5 for +34-50%
    # matching time (docs/pipeline.md, "Matching schedule"); the gated option is not measured
    rematch_below: int = 0
    # CoMatcher: a pair between groups joins a pass only where the overlap estimate gives it at
    # least this (either way); below, LightGlue matches it on its own (0: every pair the pairs
    # stage gives, retrieval's candidates included; schedule.make_schedule's pass_edges). Why:
    # passes of 3-4 sources strengthen false pairs between look-alike views the estimate puts
    # low (statue-of-liberty's opposite sides, docs/benchmarks.md). Chosen on the tuning split
    # (docs/pipeline.md, "Matching schedule"; three seeds): 0.1 against 0 gives milk-all 91.51
    # against 75.19 AUC@5, kangaroo-all 81.73 against 81.12, the wide subsets -0.09 and -0.68,
    # the Strecha scenes the same, at 1.08-1.11x LightGlue's matching time against 1.32-1.35x
    pass_min_overlap: float = 0.1
    # CoMatcher: a pair between groups that the overlap estimate gives more than this (the
    # larger way) is matched by LightGlue on its own too (1: off): such easy pairs gain nothing
    # from a pass's other sources and lose matches to them, so the passes keep the hard middle.
    # Chosen on the tuning split (docs/pipeline.md, "Matching schedule"; three seeds): 0.4
    # against off gives kangaroo-all 82.92 against 81.70 AUC@5, milk-all 91.60 against 91.61
    # (that run verified in name order, no longer on disk), kangaroo-wide 81.34 against 80.24,
    # milk-wide 86.23 against 86.18
    pass_max_overlap: float = 0.4


@dataclass
class CameraConfig:
    model: str | None = None
    params: str | None = None
    # auto: images of one size and EXIF focal share a camera; per_image: one camera each
    # (internet photos, whose EXIF is often stripped: one size does not mean one camera)
    mode: str = "auto"


@dataclass
class ConnectingConfig:
    min_track_score: float = 0.5  # verified matches scoring less do not join intra-group tracks


@dataclass
class VerificationConfig:
    max_error: float = 4.0


@dataclass
class MappingConfig:
    mapper: str = "incremental"  # incremental | global
    num_threads: int = 1  # 1: reproducible models; -1: every core (faster, varies slightly)


@dataclass
class ExecutorConfig:
    type: str = "local"  # local | ray: where features, overlap and matching run
    address: str | None = None  # a running Ray cluster (e.g. ray://head:10001); null: start one
    num_cpus: int | None = None  # CPUs of a Ray instance started here (null: all)


@dataclass
class Config:
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    grouping: GroupingConfig = field(default_factory=GroupingConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    connecting: ConnectingConfig = field(default_factory=ConnectingConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    image_list: str | None = None  # a file of image names (one a line) to use, not all
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda

    def to_dict(self) -> dict:
        return asdict(self)


CHOICES = {
    ("features", "type"): ("disk", "sift"),
    ("pairs", "mode"): ("retrieval", "exhaustive", "sequential", "file"),
    ("grouping", "score_norm"): ("group", "degree"),
    ("matcher", "type"): ("comatcher", "lightglue", "nn"),
    ("mapping", "mapper"): ("incremental", "global"),
    ("camera", "mode"): ("auto", "per_image"),
    ("device",): ("auto", "cpu", "cuda"),
    ("executor", "type"): ("local", "ray"),
}


def _check_type(value, hint, where: str):
    """Coerce ints to floats where a float is expected; otherwise the type must match."""
    allowed = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if value is None and type(None) in allowed:
        return None
    if float in allowed and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    for t in allowed:
        if (
            t is not type(None)
            and isinstance(value, t)
            and not (isinstance(value, bool) and t is not bool)
        ):
            return value
    names = " or ".join("null" if t is type(None) else t.__name__ for t in allowed)
    raise GroupmatchError(f"{where} must be {names}, got {value!r}{number_as_text(value, allowed)}")


def number_as_text(value, allowed: tuple) -> str:
    """The hint for a number YAML read as text (``1e-4``: YAML 1.1 wants ``1.0e-4``) where a
    float is expected; "" for anything else."""
    if not (isinstance(value, str) and float in allowed):
        return ""
    try:
        float(value)
    except ValueError:
        return ""
    return f" (YAML reads {value} as text: write it with a point, e.g. 1.0e-4)"


def _merge(obj, data: dict, where: str, source: str):
    hints = typing.get_type_hints(type(obj))
    valid = [f.name for f in fields(obj)]
    for key, value in data.items():
        if key not in valid:
            raise GroupmatchError(
                f"{source}: unknown key {where}{key!r}; valid keys: {', '.join(valid)}"
            )
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise GroupmatchError(f"{source}: {where}{key} must be a mapping of its keys")
            _merge(current, value, f"{where}{key}.", source)
            continue
        value = _check_type(value, hints[key], f"{source}: {where}{key}")
        path = tuple(f"{where}{key}".split("."))
        if path in CHOICES and value not in CHOICES[path]:
            raise GroupmatchError(
                f"{source}: {where}{key} must be one of {', '.join(CHOICES[path])}, got {value!r}"
            )
        setattr(obj, key, value)


def validate(config: Config, source: str) -> Config:
    """Values in range (types are checked on merge); GroupmatchError names the key."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise GroupmatchError(f"{source}: {key} must be {what}, got {_get(config, key)!r}")

    for f in fields(config):
        value = getattr(config, f.name)
        items = asdict(value).items() if dataclasses.is_dataclass(value) else [(None, value)]
        for k, v in items:
            key = f"{f.name}.{k}" if k else f.name
            if isinstance(v, float):
                need(math.isfinite(v), key, "a finite number")
    g = config.grouping
    need(0 <= g.theta_min <= 1, "grouping.theta_min", "in [0, 1]")
    need(0 <= g.theta_max <= 1, "grouping.theta_max", "in [0, 1]")
    need(g.theta_min < g.theta_max, "grouping.theta_min", "below grouping.theta_max")
    need(g.max_size >= 1, "grouping.max_size", "at least 1")
    need(0 <= config.pairs.min_overlap <= 1, "pairs.min_overlap", "in [0, 1]")
    need(config.pairs.top_k >= 1, "pairs.top_k", "at least 1")
    mk = config.features.max_keypoints
    need(mk is None or mk >= 1, "features.max_keypoints", "at least 1 (or null)")
    need(config.features.resize_max >= 64, "features.resize_max", "at least 64")
    need(
        config.matcher.weights != UNTRAINED or config.matcher.type == "comatcher",
        "matcher.weights",
        f"a file with matcher.type {config.matcher.type} ({UNTRAINED!r} is for comatcher)",
    )
    need(config.matcher.batch_size >= 1, "matcher.batch_size", "at least 1")
    need(0 <= config.matcher.pass_min_overlap <= 1, "matcher.pass_min_overlap", "in [0, 1]")
    need(
        config.matcher.pass_min_overlap < config.matcher.pass_max_overlap <= 1,
        "matcher.pass_max_overlap",
        f"above matcher.pass_min_overlap ({config.matcher.pass_min_overlap:g}) and at most 1",
    )
    need(0 <= config.matcher.filter_threshold < 1, "matcher.filter_threshold", "in [0, 1)")
    ratio = config.matcher.ratio_test
    need(ratio is None or 0 < ratio <= 1, "matcher.ratio_test", "in (0, 1] (or null)")
    score = config.connecting.min_track_score
    need(0 <= score <= 1, "connecting.min_track_score", "in [0, 1]")
    need(config.verification.max_error > 0, "verification.max_error", "positive")
    need(config.pairs.mode != "file" or bool(config.pairs.file), "pairs.file", "set for mode file")
    need(
        config.camera.mode == "auto" or config.camera.model is None,
        "camera.mode",
        "auto with a known camera (camera.model sets one camera for every image)",
    )
    need(config.pairs.window >= 1, "pairs.window", "at least 1 frame")
    need(config.pairs.loop_candidates >= 0, "pairs.loop_candidates", "at least 0")
    threads = config.mapping.num_threads
    need(threads == -1 or threads >= 1, "mapping.num_threads", "-1 (every core) or at least 1")
    cpus = config.executor.num_cpus
    need(cpus is None or cpus >= 1, "executor.num_cpus", "at least 1 (or null)")
    return config


def comatcher_weights(weights: str | None) -> Path | None:
    """The multi-view file the pipeline's CoMatcher loads for ``matcher.weights``: the trained
    file that ships for None, none (zero gates) for ``"untrained"``, else the given file."""
    if weights == UNTRAINED:
        return None
    return Path(weights) if weights else WEIGHTS_DIR / COMATCHER_WEIGHTS


def _get(config: Config, dotted: str):
    obj = config
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def merge(config: Config, data: dict, source: str = "config") -> Config:
    """A copy of ``config`` with the nested values of ``data`` applied (checked)."""
    out = Config(
        **{
            f.name: dataclasses.replace(v) if dataclasses.is_dataclass(v) else v
            for f in fields(config)
            for v in [getattr(config, f.name)]
        }
    )
    _merge(out, data, "", source)
    return validate(out, source)


def read_config_file(path: Path | str, what: str = "config") -> dict:
    """The mapping of sections a YAML config file holds ({} for an empty file); a file that
    cannot be read, is not YAML or holds something else is a one-line GroupmatchError."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise GroupmatchError(f"cannot read {what} {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).split("\n")[0]
        raise GroupmatchError(f"{what} {path} is not valid YAML{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise GroupmatchError(f"{what} {path} must be a mapping of sections, got a {kind}")
    return data


# the sections of a training config (groupmatch.training.config.default_config), told apart
# from the pipeline's so that one given to the wrong command is said so
TRAINING_SECTIONS = ("data", "model", "optim", "train")


def load_config(path: Path | str | None = None, overrides: dict | None = None) -> Config:
    """Defaults, then the YAML file, then ``overrides`` (nested dict, e.g. from CLI flags)."""
    config = Config()
    if path is not None:
        data = read_config_file(path)
        if data and set(data) <= set(TRAINING_SECTIONS) and set(data) - {"model"}:
            raise GroupmatchError(
                f"{path} is a training config ({', '.join(data)}): pass it to groupmatch train "
                "--config, or give reconstruct a pipeline config (configs/default.yaml)"
            )
        if data:
            config = merge(config, data, str(path))
    if overrides:
        config = merge(config, overrides, "command line")
    return config


def save_config(config: Config, path: Path) -> None:
    path.write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))


def read_saved_config(path: Path) -> dict | None:
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return None
    return data if isinstance(data, dict) else None


def diff_configs(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configuration dicts."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += diff_configs(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out
