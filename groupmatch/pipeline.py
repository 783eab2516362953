"""The ``reconstruct`` job: the stages in order, each skipping the work already in OUT.

OUT holds only groupmatch's own files (``OUTPUT_FILES``); ``config.yaml`` (the last run's
settings) or ``stages.json`` mark it as a groupmatch output. A rerun resumes: the stages whose
settings did not change keep their files, the first one whose settings changed is redone with
every stage after it (:mod:`.stages`); ``overwrite`` starts over.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
from collections import Counter
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

from .colmap_db import (
    build_database,
    cameras_by_name,
    check_camera,
    database_ok,
    parse_camera,
    verified_pairs,
)
from .config import (
    COMATCHER_WEIGHTS,
    UNTRAINED,
    Config,
    comatcher_weights,
    load_config,
    read_saved_config,
    save_config,
)
from .errors import GroupmatchError
from .features import describe_changes, extract, sync_features
from .images import first_image_size, list_images
from .io import (
    LOCK,
    atomic_write,
    list_feature_names,
    names_to_pair,
    output_lock,
    read_pairs,
    remove_outputs,
    write_pairs,
)
from .mapping import MAPPERS, finite_or_none, model_stats
from .mapping import reconstruct as reconstruct_models
from .matching import FeatureCache, match_pairs
from .stages import StageRecords, names_digest, stage_settings
from .text import plural

logger = logging.getLogger("groupmatch")

OUTPUT_FILES = (
    "config.yaml",
    "state.json",
    "stages.json",
    "features.h5",
    "overlap.npy",
    "overlap.json",
    "images.txt",
    "pairs.txt",
    "groups.json",
    "tracks.h5",
    "matches.h5",
    "matches.rematch.h5",  # groupwise.rematch_weak_pairs' scratch, left by a killed run
    "database.db",
    "sparse",
    "summary.json",
    "report.html",
    "report",
    "log.txt",
)


def check_output(image_dir: Path, out_dir: Path, overwrite: bool) -> None:
    """Refuse an OUT that groupmatch may not write: inside the images, a file, or a folder
    with other files than a groupmatch output's (unless ``overwrite``)."""
    image_dir, out_dir = image_dir.resolve(), out_dir.resolve()
    if out_dir == image_dir or image_dir in out_dir.parents:
        raise GroupmatchError(
            f"output folder {out_dir} is inside the image folder {image_dir}: choose another"
        )
    if out_dir.exists() and not out_dir.is_dir():
        raise GroupmatchError(f"output {out_dir} is a file: choose a folder")
    saved_path = out_dir / "config.yaml"
    contents = [p for p in out_dir.iterdir() if p.name != LOCK] if out_dir.is_dir() else []
    if contents and not overwrite:
        saved = read_saved_config(saved_path) if saved_path.exists() else None
        if saved is None and not StageRecords(out_dir).exists():
            raise GroupmatchError(
                f"output folder {out_dir} is not empty and is not a groupmatch output: "
                "choose an empty folder (or pass --overwrite to replace groupmatch's files there)"
            )


def prepare_output(image_dir: Path, out_dir: Path, config: Config, overwrite: bool) -> None:
    """Check that OUT may be written, clear it for ``overwrite``, and save the configuration
    (under the run's :func:`~groupmatch.io.output_lock`)."""
    check_output(image_dir, out_dir, overwrite)
    out_dir = out_dir.resolve()
    saved_path = out_dir / "config.yaml"
    if out_dir.is_dir() and not overwrite:
        open_records(out_dir)  # before config.yaml is replaced: an older OUT's records from it
    if overwrite:
        remove_outputs(out_dir, OUTPUT_FILES)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, saved_path)


def start_from_features(out_dir: Path | str, features: Path | str, config: Config) -> Path:
    """Make ``out_dir`` a new OUT for ``config`` that starts from a copy of ``features`` (an
    earlier run's ``features.h5``, made with the same feature settings): a run there extracts
    only what the file lacks. Used to compare matchers on the same features."""
    out_dir = Path(out_dir)
    for name in ("config.yaml", "features.h5"):
        if (out_dir / name).exists():
            raise GroupmatchError(f"{out_dir / name} exists: start from features in a new folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, out_dir / "config.yaml")
    tmp = out_dir / "features.h5.tmp"
    shutil.copyfile(features, tmp)
    os.replace(tmp, out_dir / "features.h5")
    return out_dir


def open_records(out_dir: Path) -> StageRecords:
    """OUT's stage records; an OUT written before they existed gets them from its config.yaml
    (its files all agree with it: a run with other settings was refused then)."""
    records = StageRecords(out_dir)
    saved_path, summary_path = out_dir / "config.yaml", out_dir / "summary.json"
    if not records.exists() and saved_path.exists():
        try:
            saved = load_config(None, read_saved_config(saved_path) or {}).to_dict()
        except GroupmatchError:  # from another version: nothing is kept
            return records
        try:
            timings = json.loads(summary_path.read_text())["timings"]
        except (OSError, ValueError, KeyError, TypeError):
            timings = {}
        try:
            images = json.loads((out_dir / "state.json").read_text())["images"]
        except (OSError, ValueError, KeyError, TypeError):
            images = None
        records.adopt(saved, timings, images)
    return records


@contextmanager
def log_to_file(path: Path):
    """Copy every groupmatch message (debug included) to ``path`` for the duration."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    if logger.level == logging.NOTSET or logger.level > logging.DEBUG:
        logger.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        handler.close()


def _stderr_is_fd2() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is both
        return False


@contextmanager
def native_log_to_file(path: Path):
    """Send what native libraries write to the process's stderr (pycolmap's glog, at INFO, and
    OpenCV's warnings) to ``path`` for the duration. Python's own stderr (progress bars, the
    console messages) stays on the terminal, through a copy of the original descriptor."""
    import pycolmap

    if sys.stderr is not None:
        sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to capture
        yield
        return
    swap = _stderr_is_fd2()
    old_stderr, console, handlers = sys.stderr, None, []
    if swap:
        console = os.fdopen(os.dup(saved), "w", buffering=1, errors="replace")
        handlers = [
            h
            for h in logger.handlers + logging.getLogger().handlers
            if type(h) is logging.StreamHandler and h.stream is old_stderr
        ]
    log_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    old_level = pycolmap.logging.minloglevel
    os.dup2(log_fd, 2)
    os.close(log_fd)
    if swap:
        sys.stderr = console
        for h in handlers:
            h.setStream(console)
    pycolmap.logging.minloglevel = 0
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old_level
        if swap:
            console.flush()
            sys.stderr = old_stderr
            for h in handlers:
                h.setStream(old_stderr)
            console.close()
        os.dup2(saved, 2)
        os.close(saved)


def _sync_image_list(out_dir: Path, image_dir: Path, names: list[str]) -> None:
    """When the set of images changed since the last run, drop what depends on all of them."""
    state_path = out_dir / "state.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {}
    if state.get("images") != names:
        remove_outputs(
            out_dir,
            ("overlap.npy", "overlap.json", "images.txt", "pairs.txt", "groups.json")
            + ("database.db",)
            + ("sparse", "summary.json", "report.html", "report"),
        )
    new_state = {"images": names, "image_dir": str(image_dir.resolve())}
    if state != new_state:
        atomic_write(state_path, json.dumps(new_state))


def make_pairwise_matcher(config: Config):
    kind = config.matcher.type
    if kind == "nn":
        from .matching import NearestNeighborMatcher

        ratio = config.matcher.ratio_test
        if ratio is None and config.features.type == "sift":
            ratio = 0.8
        return NearestNeighborMatcher({"ratio_test": ratio})
    from .matching import LightGlueMatcher

    conf = {
        "filter_threshold": config.matcher.filter_threshold,
        "batch_size": config.matcher.batch_size,
    }
    if config.matcher.weights and kind == "lightglue":
        conf["weights"] = config.matcher.weights
    return LightGlueMatcher(conf, device=config.device)


def _write_summary(out_dir: Path, summary: dict) -> dict:
    summary["mean_reproj_error"] = finite_or_none(summary["mean_reproj_error"])
    atomic_write(out_dir / "summary.json", json.dumps(summary, indent=2, allow_nan=False))
    return summary


def stage_overlap(
    features_path: Path,
    out_dir: Path,
    config: Config,
    executor=None,
    names: list[str] | None = None,
) -> list[tuple[str, str]]:
    """overlap.npy, images.txt and pairs.txt of ``names`` (default: every image with features);
    returns the pairs to match."""
    from .retrieval import exhaustive_pairs
    from .retrieval import run as run_retrieval

    conf = {
        "min_overlap": config.pairs.min_overlap,
        "top_k": config.pairs.top_k,
        "seed": config.seed,
    }
    if config.pairs.mode == "sequential":
        conf.update(
            sequential_window=config.pairs.window, loop_candidates=config.pairs.loop_candidates
        )
    paths = run_retrieval(
        features_path,
        out_dir,
        conf,
        executor=executor,
        overlap_path=config.pairs.overlap,
        names_path=config.pairs.overlap_names,
        names=names,
    )
    names = paths["images"].read_text(encoding="utf-8").splitlines()
    if config.pairs.mode == "exhaustive":
        pairs = exhaustive_pairs(names)
    elif config.pairs.mode == "file":
        pairs = read_pairs_file(config.pairs.file, set(names))
    else:
        return read_pairs(paths["pairs"])
    if read_pairs(paths["pairs"]) != pairs:
        write_pairs(paths["pairs"], pairs)
    return pairs


def read_pairs_file(path: str | None, names: set[str]) -> list[tuple[str, str]]:
    """A user's pairs file, checked against the images; each pair once, in the file's order."""
    if not path:
        raise GroupmatchError("pairs mode 'file' needs a file: pass --pairs-file PAIRS.txt")
    try:
        pairs = read_pairs(path)
    except OSError as exc:
        raise GroupmatchError(f"cannot read pairs file {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise GroupmatchError(f"{exc}: fix the line") from None
    out, seen = [], set()
    for a, b in pairs:
        for name in (a, b):
            if name not in names:
                raise GroupmatchError(
                    f"pairs file {path} names {name!r}, which is not among the readable images"
                )
        key = tuple(sorted((a, b)))
        if a != b and key not in seen:
            seen.add(key)
            out.append((a, b))
    if not out:
        raise GroupmatchError(
            f"pairs file {path} holds no pair of two different images: list at least one "
            "'name0 name1' line"
        )
    return out


def read_image_list(path: str, available: list[str]) -> list[str]:
    """The images named in ``path`` (one relative name a line), in the folder's order."""
    try:
        wanted = [
            line.strip()
            for line in Path(path).read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise GroupmatchError(
            f"cannot read image list {path}: {why}: pass a UTF-8 text file of image names, one "
            "a line, relative to the image folder"
        ) from None
    if not wanted:
        raise GroupmatchError(
            f"image list {path} names no image: write one image name a line (relative to the "
            "image folder), or leave out --image-list to use every image"
        )
    missing = sorted(set(wanted) - set(available))
    if missing:
        raise GroupmatchError(
            f"image list {path} names {len(missing)} image(s) not in the folder, e.g. "
            f"{missing[0]!r}: fix the list (names are relative to the image folder)"
        )
    keep = set(wanted)
    return [n for n in available if n in keep]


def stage_grouping(out_dir: Path, names: list[str], config: Config) -> list[list[str]]:
    """groups.json from the overlap estimate (Algorithm 1)."""
    from .grouping import group_images, read_groups, summarize_groups, write_groups

    path = out_dir / "groups.json"
    if not path.exists():
        overlap = read_overlap(out_dir)
        params = {**vars(config.grouping), "min_overlap": config.pairs.min_overlap}
        groups = group_images(overlap, **params)
        write_groups(path, [[names[i] for i in g] for g in groups], params)
    groups, _ = read_groups(path)
    logger.info("groups: %s", summarize_groups(groups))
    # members in image order, not in the order Algorithm 1 added them (groups.json keeps that):
    # the work on a group depends on its members' order (pair directions), and a group that a
    # changed collection forms again from the same photos is then the same work, kept
    index = {n: i for i, n in enumerate(names)}
    return [sorted(g, key=index.__getitem__) for g in groups]


def read_overlap(out_dir: Path) -> np.ndarray:
    """The overlap stage's co-visibility estimate (n x n, in ``images.txt``'s order)."""
    return np.load(out_dir / "overlap.npy", allow_pickle=False)


def pair_estimates(out_dir: Path) -> dict[str, float]:
    """Every pair's overlap estimate, the larger way (what the pass gates compare), under both
    ``names_to_pair`` keys."""
    names = (out_dir / "images.txt").read_text().split()
    overlap = read_overlap(out_dir)
    return {
        names_to_pair(a, b): float(max(overlap[i, j], overlap[j, i]))
        for i, a in enumerate(names)
        for j, b in enumerate(names)
    }


def matching_schedule(
    out_dir: Path,
    names: list[str],
    groups: list[list[str]],
    pairs: list[tuple[str, str]],
    config: Config,
):
    """The matching schedule of a groupwise run (``schedule.make_schedule`` over image
    indices); with ``matcher.pass_min_overlap`` / ``pass_max_overlap`` only the pairs the
    overlap estimate gives that much / at most that much join passes."""
    from .schedule import covisible_edges, make_schedule

    index = {n: i for i, n in enumerate(names)}
    edges = [(index[a], index[b]) for a, b in pairs]
    low, high = config.matcher.pass_min_overlap, config.matcher.pass_max_overlap
    gated = low > 0 or high < 1
    in_passes = covisible_edges(edges, read_overlap(out_dir), low, high) if gated else None
    return make_schedule([[index[n] for n in g] for g in groups], edges, in_passes)


def groupwise_pairs(groups: list[list[str]], schedule, names: list[str]) -> list[tuple[str, str]]:
    """Every pair a groupwise run matched, in the order and direction it verifies them: the
    member pairs of each group (connecting matches every one, co-visible or not), then the
    passes' pairs, then the pairwise rest (``schedule`` over indices into ``names``)."""
    intra = [(a, b) for g in groups for i, a in enumerate(g) for b in g[i + 1 :]]
    cross = [p for ps in schedule.passes for p in ps.pairs] + schedule.pairwise
    return intra + [(names[a], names[b]) for a, b in cross]


def run_schedule(out_dir: Path, config: Config | None = None):
    """A finished groupwise run's (names, groups, matching schedule), rebuilt from its
    images.txt, groups.json, pairs.txt and overlap.npy with its own config.yaml (the gates;
    ``config``: that file, read already)."""
    names = (out_dir / "images.txt").read_text(encoding="utf-8").split()
    config = config or load_config(out_dir / "config.yaml")
    groups = stage_grouping(out_dir, names, config)
    pairs = read_pairs(out_dir / "pairs.txt")
    return names, groups, matching_schedule(out_dir, names, groups, pairs, config)


def run_pairs(out_dir: Path) -> list[tuple[str, str]]:
    """The pairs a finished run in ``out_dir`` verified, in its order and direction (a pair's
    RANSAC samples depend on which image comes first, so another direction is another
    verification): pairs.txt for a pairwise matcher; for the groupwise one
    :func:`groupwise_pairs` of its :func:`run_schedule`."""
    config = load_config(out_dir / "config.yaml")
    if config.matcher.type != "comatcher":
        return read_pairs(out_dir / "pairs.txt")
    names, groups, schedule = run_schedule(out_dir, config)
    return groupwise_pairs(groups, schedule, names)


def group_size_histogram(groups) -> dict[str, int]:
    """{size: number of groups of that size}, sizes as strings (JSON keys), ascending."""
    sizes = Counter(len(g) for g in groups)
    return {str(k): sizes[k] for k in sorted(sizes)}


def matched_by(summary: dict) -> str:
    """Which matcher computed the pairs of a run, for its final line: e.g. '15 in 3 groups
    (LightGlue), 40 in 10 CoMatcher passes, 0 pairwise'."""
    if "passes" not in summary:
        return "pairwise"
    passes = plural(summary["passes"], "CoMatcher pass", "CoMatcher passes")
    return (
        f"{summary['intra_pairs']} inside {plural(summary['groups'], 'group')}, "
        f"{summary['pass_pairs']} in {passes}, "
        f"{summary['pairwise_pairs']} pairwise"
    )


def many_cameras_advice(num_images: int, num_cameras: int, per_image: bool) -> str | None:
    """The warning for a groupwise run on what looks like internet photos (one camera per
    image asked for, or at least 5 cameras and one for every 4 images or fewer), else None:
    there the default is not ahead of pairwise LightGlue and costs more (docs/benchmarks.md,
    statue-of-liberty).
    A capture with one or a few cameras, or a video, gets none."""
    if not (per_image or (num_cameras >= 5 and 4 * num_cameras >= num_images)):
        return None
    cameras = "one camera per photo" if per_image else f"{num_cameras} cameras"
    return (
        f"{cameras} for {plural(num_images, 'photo')}, as internet photos have: on such "
        "collections the groupwise default is not ahead of pairwise matching today (a statue: "
        "AUC@5 28.6 against 28.1 over three seeds, each method's seeds ranging 19-34, "
        "docs/benchmarks.md); --matcher lightglue does as well for less matching time"
    )


def make_comatcher(config: Config, **conf):
    """CoMatcher with the multi-view modules of ``matcher.weights``: by default the trained file
    that ships (``groupmatch/weights/comatcher_disk.pt``, docs/MODEL_CARD.md); ``"untrained"``
    for zero gates (LightGlue's trunk with CoMatcher's multi-view correlation). ``conf``: more
    ``CoMatcher`` options (benchmarks' ablations)."""
    from .models.comatcher import load_comatcher
    from .models.weights import select_device, shipped_weight_path

    weights = config.matcher.weights
    path = comatcher_weights(weights) if weights else shipped_weight_path(COMATCHER_WEIGHTS)
    return load_comatcher(
        mv_weights=path,
        device=select_device(config.device),
        filter_threshold=config.matcher.filter_threshold,
        correlation=config.matcher.correlation,
        target_cross=config.matcher.target_cross,
        **conf,
    )


def check_weights(config: Config) -> None:
    """Open ``--weights`` (``torch.load(weights_only=True)``) and check its layout by building,
    on the CPU, the model that takes it: before any stage runs, not after hours of features."""
    path = config.matcher.weights
    comatcher = config.matcher.type == "comatcher"
    if config.matcher.type == "nn" or path == UNTRAINED:
        return
    if not path:  # the default: the shipped CoMatcher file, whose layout the tests check
        if comatcher:
            from .models.weights import shipped_weight_path

            shipped_weight_path(COMATCHER_WEIGHTS)  # missing: an error that says to reinstall
        return
    cpu = replace(config, device="cpu")
    try:
        if comatcher:
            make_comatcher(cpu)
        else:
            make_pairwise_matcher(cpu)
    except GroupmatchError as exc:
        if str(path) in str(exc):
            raise
        kind = "CoMatcher's multi-view" if comatcher else "LightGlue's"
        raise GroupmatchError(
            f"--weights {path}: {exc}: pass a checkpoint of {kind} weights"
        ) from None


def reconstruct(
    image_dir: Path | str,
    out_dir: Path | str,
    config: Config | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Run every stage from photos to ``OUT/sparse/<k>``; returns the summary (also written to
    ``OUT/summary.json``). Stages already done in OUT are skipped."""
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    config = config or Config()
    known_camera = parse_camera(config.camera.model, config.camera.params)
    names = list_images(image_dir)
    if config.matcher.type != "nn" and config.features.type != "disk":
        raise GroupmatchError(
            f"--matcher {config.matcher.type} needs DISK features (its weights are DISK-LightGlue's"
            "): use --features disk, or --matcher nn for SIFT"
        )
    if config.image_list:
        names = read_image_list(config.image_list, names)
    if known_camera is not None:
        check_camera(known_camera, *first_image_size(image_dir, names))
    if config.pairs.overlap:  # a user's overlap is checked before any stage runs
        from .retrieval import given_overlap

        names_path = config.pairs.overlap_names
        given_overlap(Path(config.pairs.overlap), names_path and Path(names_path), names)
    if config.mapping.mapper not in MAPPERS:
        raise GroupmatchError(f"unknown mapper {config.mapping.mapper!r}: use {', '.join(MAPPERS)}")
    if config.pairs.mode == "file":  # checked now, not after the features
        read_pairs_file(config.pairs.file, set(names))
    check_weights(config)
    check_output(image_dir, out_dir, overwrite)
    with output_lock(out_dir):
        return _locked_reconstruct(
            image_dir, out_dir, config, names, known_camera, overwrite, progress
        )


def _locked_reconstruct(image_dir, out_dir, config, names, known_camera, overwrite, progress):
    prepare_output(image_dir, out_dir, config, overwrite)
    with log_to_file(out_dir / "log.txt"), native_log_to_file(out_dir / "log.txt"):
        logger.debug("reconstruct %s -> %s: %s", image_dir, out_dir, config.to_dict())
        records = StageRecords(out_dir)
        changes = photo_changes(image_dir, out_dir, names, records)
        if changes:
            logger.info("%s since the last run", describe_changes(changes))
            changed = set(changes["removed"]) | set(changes["replaced"])
            records.images_changed(changed)
        records.plan(stage_settings(config.to_dict(), names))  # what changed is redone
        summary_path = out_dir / "summary.json"
        if summary_path.exists() and (out_dir / "sparse").is_dir():
            done = json.loads(summary_path.read_text())
            done.pop("changes", None)  # that run's news, not this one's
            if not done.get("num_models"):  # that run failed, and would again
                why = done.get("error") or no_model_reason(  # summaries before "error"
                    image_dir, done["total"], done["pairs"], out_dir / "database.db"
                )
                raise GroupmatchError(f"{why} (see OUT/report.html)", exit_code=1)
            return done
        from .executor import make_executor

        e = config.executor
        with make_executor(e.type, e.address, e.num_cpus) as executor:
            summary = _run_stages(
                image_dir, out_dir, config, names, known_camera, progress, executor, records
            )
        if changes:
            summary["changes"] = changes
            _write_summary(out_dir, summary)
        return summary


def photo_changes(
    image_dir: Path, out_dir: Path, names: list[str], records: StageRecords
) -> dict[str, list[str]] | None:
    """The photos removed, replaced or added since the last run that got past the features
    (``features.sync_features``, which drops the stale features), or None: a first run, or
    one that goes on where it stopped, changes nothing."""
    features = out_dir / "features.h5"
    if not features.is_file():
        return None
    changes = sync_features(image_dir, features, names)
    before = (records.settings("overlap") or {}).get("images")
    if before is None or before == names_digest(names):
        changes["added"] = []  # still the last run's images (or an unfinished first run)
    return changes if any(changes.values()) else None


def _run_stages(
    image_dir: Path,
    out_dir: Path,
    config: Config,
    names: list[str],
    known_camera,
    progress: bool,
    executor,
    records: StageRecords,
) -> dict:
    settings = stage_settings(config.to_dict(), names)
    timings: dict[str, float] = {}
    # CPU time of this process: Ray's workers are other processes, so none is given for them
    cpu_timings: dict[str, float | None] | None = {} if executor.name != "ray" else None
    memory: dict[str, float | None] = {}
    counts: dict[str, int] = {}

    def stage(name: str):  # records the stage's settings, its times and peak memory
        return records.run(name, settings[name], timings, memory, cpu_timings)

    if executor.name == "ray" and config.device != "cpu":
        # Ray tasks ask for no GPU, and the matchers are sent to them as they are built
        logger.info("--executor ray: models run on the CPU")
        config = replace(config, device="cpu")

    with stage("features"):
        features_path, names, skipped = extract(
            image_dir,
            out_dir / "features.h5",
            {**vars(config.features)},
            names,
            device=config.device,
            progress=progress,
            executor=executor,
        )
    if len(names) < 2:
        raise GroupmatchError(
            f"{image_dir} has {len(names)} readable image(s): a reconstruction needs at least "
            "two images that overlap"
        )
    _sync_image_list(out_dir, image_dir, names)

    with stage("overlap"):
        pairs = stage_overlap(features_path, out_dir, config, executor, names)
    matches_path = out_dir / "matches.h5"
    cache = FeatureCache(features_path)

    if config.matcher.type == "comatcher":
        from . import connecting, groupwise
        from .schedule import schedule_stats

        with stage("grouping"):
            groups = stage_grouping(out_dir, names, config)
        lightglue = make_pairwise_matcher(
            replace(config, matcher=replace(config.matcher, type="lightglue", weights=None))
        )
        per_image = config.camera.mode == "per_image"
        cameras = cameras_by_name(image_dir, names, features_path, known_camera, per_image)
        advice = many_cameras_advice(len(names), len({id(c) for c in cameras.values()}), per_image)
        if advice:
            logger.warning(advice)
        with stage("connecting"):
            connected = connecting.run(
                groups,
                cache.__getitem__,
                lightglue,
                out_dir / "tracks.h5",
                matches_path,
                cameras,
                seed=config.seed,
                max_error=config.verification.max_error,
                progress=progress,
                min_track_score=config.connecting.min_track_score,
            )
        schedule = matching_schedule(out_dir, names, groups, pairs, config)
        with stage("matching"):
            run_counts = groupwise.run(
                schedule,
                names,
                cache.__getitem__,
                make_comatcher(config),
                lightglue,
                features_path,
                out_dir / "tracks.h5",
                matches_path,
                progress=progress,
                executor=executor,
                rematch_below=config.matcher.rematch_below,
                covisible=read_overlap(out_dir) if config.matcher.rematch_below else None,
            )
        cache.keep_only(set())
        matched = groupwise_pairs(groups, schedule, names)
        counts = {
            "groups": len(groups),
            "group_sizes": group_size_histogram(groups),
            **schedule_stats(schedule),
            "intra_pairs": sum(len(g) * (len(g) - 1) // 2 for g in groups),
            # what this run computed: less than the above when it kept an earlier run's work
            "groups_connected": connected,
            "passes_run": run_counts["passes_run"],
            # matcher.rematch_below: pass pairs matched again by LightGlue, and those it won
            "rematched": run_counts["rematched"],
            "rematch_replaced": run_counts["rematch_replaced"],
        }
    else:
        with stage("matching"):
            match_pairs(
                make_pairwise_matcher(config),
                features_path,
                pairs,
                matches_path,
                batch_size=config.matcher.batch_size,
                progress=progress,
                executor=executor,
            )
        matched = pairs

    database_path = out_dir / "database.db"
    with stage("verification"):
        if database_path.exists() and not database_ok(database_path, names):
            logger.warning(
                "%s cannot be read (damaged?): rebuilt from matches.h5 and features.h5",
                database_path,
            )
            database_path.unlink()
        if not database_path.exists():
            stats = build_database(
                image_dir,
                features_path,
                matches_path,
                names,
                matched,
                database_path,
                known_camera,
                seed=config.seed,
                max_error=config.verification.max_error,
                per_image=config.camera.mode == "per_image",
            )
            logger.info("verified %d of %s", stats["verified"], plural(stats["pairs"], "pair"))

    with stage("mapping"):
        models = reconstruct_models(
            database_path,
            image_dir,
            out_dir / "sparse",
            len(names),
            seed=config.seed,
            fix_intrinsics=known_camera is not None,
            mapper=config.mapping.mapper,
            num_threads=config.mapping.num_threads,
        )

    failure = (
        None if models else no_model_reason(image_dir, len(names), len(matched), database_path)
    )
    summary = model_stats(models[0] if models else None, len(names))
    summary.update(
        num_models=len(models),
        models=[m.num_reg_images() for m in models],
        pairs=len(matched),
        **counts,
        skipped_images=[n for n, _ in skipped],
        timings=timings,
        cpu_timings=cpu_timings,
        peak_memory_mb=memory,
    )
    if failure:
        summary["error"] = failure  # the report shows it
    _write_summary(out_dir, summary)
    from .report import write_report

    write_report(out_dir, image_dir)
    if failure:
        raise GroupmatchError(f"{failure} (see OUT/report.html)", exit_code=1)
    if len(models) > 1:
        logger.warning(
            "the images form %d separate models (%s images): written to %s/sparse/0..%d",
            len(models),
            ", ".join(str(m.num_reg_images()) for m in models),
            out_dir,
            len(models) - 1,
        )
    return summary


def no_model_reason(image_dir: Path, num_images: int, num_pairs: int, database_path: Path) -> str:
    """Why the mapper built no model, by the verified pairs of the database (15 inliers or
    more, the mapper's minimum): too few to connect the photos, or enough but none with the
    baseline to start a model."""
    verified = len(verified_pairs(database_path, 15)) if database_path.is_file() else 0
    head = f"no model could be built from the {plural(num_images, 'image')} of {image_dir}: "
    if verified < num_images - 1:
        why = (
            f"only {verified} of {plural(num_pairs, 'pair')} verified (15 or more inliers), too "
            "few to connect them; check that the photos overlap"
        )
    else:
        why = (
            f"{verified} of {plural(num_pairs, 'pair')} verified, but none has the baseline to "
            "start a model: photos taken from one spot (a panorama) or copies of one photo, or "
            "a wrong --camera-params"
        )
    return head + why


def extract_into(
    image_dir: Path | str,
    out_dir: Path | str,
    config: Config | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[Path, list[str], list[tuple[str, str]]]:
    """``groupmatch extract``: ``OUT/features.h5`` only, under the rule of a rerun: features
    made with other settings (and the files of the stages after them) are replaced only with
    ``overwrite``; an interrupted extraction goes on. Returns what ``features.extract`` does."""
    out_dir, config = Path(out_dir), config or Config()
    if out_dir.exists() and not out_dir.is_dir():
        raise GroupmatchError(f"output {out_dir} is a file: choose a folder")
    names = list_images(image_dir)
    with output_lock(out_dir):
        return _locked_extract(image_dir, out_dir, config, names, overwrite, progress)


def _locked_extract(image_dir, out_dir, config, names, overwrite, progress):
    records = open_records(out_dir)
    settings = stage_settings(config.to_dict())["features"]
    records.claim("features", settings, overwrite)
    overlap = records.settings("overlap")
    if overlap is not None:  # other images than the run's: its later stages could not be kept
        records.claim("overlap", {**overlap, "images": names_digest(names)}, overwrite=False)
    with records.run("features", settings):
        return extract(
            image_dir,
            out_dir / "features.h5",
            vars(config.features),
            names,
            device=config.device,
            progress=progress,
        )


def overlap_into(
    out_dir: Path | str,
    pairs: dict | None = None,
    overwrite: bool = False,
) -> list[tuple[str, str]]:
    """``groupmatch overlap``: the overlap stage on ``OUT/features.h5``, with the settings OUT
    recorded for it (the defaults if none) changed by ``pairs`` (e.g. ``{"min_overlap": 0.2}``).
    An estimate made with other settings (and the files of the stages after it) is replaced only
    with ``overwrite``. Returns the pairs to match."""
    out_dir = Path(out_dir)
    if not (out_dir / "features.h5").is_file():
        raise GroupmatchError(
            f"{out_dir / 'features.h5'} does not exist: run 'groupmatch extract IMAGES {out_dir}'"
        )
    with output_lock(out_dir):
        return _locked_overlap(out_dir, pairs, overwrite)


def _locked_overlap(out_dir: Path, pairs: dict | None, overwrite: bool) -> list[tuple[str, str]]:
    records = open_records(out_dir)
    recorded = records.settings("overlap") or {}
    base = {"pairs": recorded.get("pairs", {}), "seed": recorded.get("seed", Config.seed)}
    config = load_config(None, {**base, "pairs": {**base["pairs"], **(pairs or {})}})
    features = out_dir / "features.h5"
    if not features.is_file():
        raise GroupmatchError(
            f"{features} does not exist: run 'groupmatch extract IMAGES {out_dir}'"
        )
    images = recorded.get("images") or names_digest(list_feature_names(features))
    settings = {**stage_settings(config.to_dict())["overlap"], "images": images}
    records.claim("overlap", settings, overwrite)
    with records.run("overlap", settings):
        return stage_overlap(features, out_dir, config)


@contextmanager
def grouping_records(
    output: Path | str,
    overlap_path: Path | str,
    names_path: Path | str | None,
    symmetrize: str,
    params: dict,
    overwrite: bool = False,
):
    """Around ``groupmatch group``: when ``output`` is a run's ``OUT/groups.json``, groups made
    with other settings or from other files (and the later stages' files) are replaced only with
    ``overwrite``, and the new ones are recorded; elsewhere it does nothing. Yields whether
    ``output`` is such a run's file (its records, not the file, then decide a replacement)."""
    output = Path(output)
    out_dir = output.parent
    is_run = (out_dir / "stages.json").exists() or (out_dir / "config.yaml").exists()
    if output.name != "groups.json" or not is_run:
        yield False
        return

    def source(path):
        if path is None:
            return None
        path = Path(path).resolve()
        inside = out_dir.resolve() in path.parents
        return path.relative_to(out_dir.resolve()).as_posix() if inside else str(path)

    from .stages import grouping_settings

    settings = grouping_settings(
        params,
        {"overlap": source(overlap_path), "names": source(names_path), "symmetrize": symmetrize},
    )
    records = open_records(out_dir)
    records.claim("grouping", settings, overwrite)
    with records.run("grouping", settings):
        yield True
