"""The ``reconstruct`` job: the stages in order, each skipping the work already in OUT.

OUT holds only groupmatch's own files (``OUTPUT_FILES``); ``config.yaml`` marks it as a groupmatch
output and decides whether a rerun may resume (same settings) or needs ``overwrite``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

from .colmap_db import build_database, parse_camera
from .config import Config, diff_configs, read_saved_config, save_config
from .errors import GroupmatchError
from .features import extract
from .images import list_images
from .io import read_pairs, write_pairs
from .mapping import finite_or_none, model_stats, reconstruct_incremental

logger = logging.getLogger("groupmatch")

OUTPUT_FILES = (
    "config.yaml",
    "state.json",
    "features.h5",
    "overlap.npy",
    "images.txt",
    "pairs.txt",
    "groups.json",
    "tracks.h5",
    "matches.h5",
    "database.db",
    "sparse",
    "summary.json",
    "report.html",
    "log.txt",
)
# settings that do not change any output, so a rerun may change them and still resume
RESUMABLE_KEYS = {"device", "matcher.batch_size"}


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def remove_outputs(out_dir: Path, names=OUTPUT_FILES) -> None:
    """Delete groupmatch's own files (and their temporaries) from ``out_dir``, nothing else."""
    for name in names:
        for suffix in ("", ".tmp"):
            _remove(out_dir / f"{name}{suffix}")


def prepare_output(image_dir: Path, out_dir: Path, config: Config, overwrite: bool) -> None:
    """Check that OUT may be written, clear it for ``overwrite``, and save the configuration."""
    image_dir, out_dir = image_dir.resolve(), out_dir.resolve()
    if out_dir == image_dir or image_dir in out_dir.parents:
        raise GroupmatchError(
            f"output folder {out_dir} is inside the image folder {image_dir}: choose another"
        )
    if out_dir.exists() and not out_dir.is_dir():
        raise GroupmatchError(f"output {out_dir} is a file: choose a folder")
    saved_path = out_dir / "config.yaml"
    contents = list(out_dir.iterdir()) if out_dir.is_dir() else []
    if contents and not overwrite:
        saved = read_saved_config(saved_path) if saved_path.exists() else None
        if saved is None:
            raise GroupmatchError(
                f"output folder {out_dir} is not empty and is not a groupmatch output: "
                "choose an empty folder (or pass --overwrite to replace groupmatch's files there)"
            )
        changed = [k for k in diff_configs(saved, config.to_dict()) if k not in RESUMABLE_KEYS]
        if changed:
            raise GroupmatchError(
                f"{out_dir} holds a run with other settings ({', '.join(changed)} differ): "
                "pass --overwrite to start over, or choose another output folder"
            )
    if overwrite:
        remove_outputs(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_config(config, saved_path)


@contextmanager
def timed(timings: dict, stage: str):
    start = time.perf_counter()
    yield
    timings[stage] = round(timings.get(stage, 0.0) + time.perf_counter() - start, 3)


def _sync_image_list(out_dir: Path, names: list[str]) -> None:
    """When the set of images changed since the last run, drop what depends on all of them."""
    state_path = out_dir / "state.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {}
    if state.get("images") != names:
        remove_outputs(
            out_dir,
            ("overlap.npy", "images.txt", "pairs.txt", "groups.json", "tracks.h5", "database.db")
            + ("sparse", "summary.json", "report.html"),
        )
        tmp = state_path.with_name("state.json.tmp")
        tmp.write_text(json.dumps({"images": names}))
        os.replace(tmp, state_path)


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def make_pairwise_matcher(config: Config):
    kind = config.matcher.type
    if kind == "nn":
        from .matching import NearestNeighborMatcher

        ratio = config.matcher.ratio_test
        if ratio is None and config.features.type == "sift":
            ratio = 0.8
        return NearestNeighborMatcher({"ratio_test": ratio})
    raise GroupmatchError(f"matcher {kind!r} is not available yet: use --matcher nn")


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
    prepare_output(image_dir, out_dir, config, overwrite)
    timings: dict[str, float] = {}

    with timed(timings, "features"):
        features_path, names, skipped = extract(
            image_dir,
            out_dir / "features.h5",
            {**vars(config.features)},
            names,
            device=config.device,
            progress=progress,
        )
    if not names:
        raise GroupmatchError(f"none of the images in {image_dir} could be read")
    _sync_image_list(out_dir, names)

    pairs_path = out_dir / "pairs.txt"
    with timed(timings, "pairs"):
        if not pairs_path.exists():
            write_pairs(pairs_path, exhaustive_pairs(names))
        pairs = read_pairs(pairs_path)

    with timed(timings, "matching"):
        from .matching import match_pairs

        match_pairs(
            make_pairwise_matcher(config),
            features_path,
            pairs,
            out_dir / "matches.h5",
            batch_size=config.matcher.batch_size,
            progress=progress,
        )

    database_path = out_dir / "database.db"
    with timed(timings, "verification"):
        if not database_path.exists():
            stats = build_database(
                image_dir,
                features_path,
                out_dir / "matches.h5",
                names,
                pairs,
                database_path,
                known_camera,
                seed=config.seed,
                max_error=config.verification.max_error,
            )
            logger.info("verified %d of %d pairs", stats["verified"], stats["pairs"])

    summary_path = out_dir / "summary.json"
    if summary_path.exists() and (out_dir / "sparse").is_dir():
        return json.loads(summary_path.read_text())
    with timed(timings, "mapping"):
        models = reconstruct_incremental(
            database_path,
            image_dir,
            out_dir / "sparse",
            len(names),
            seed=config.seed,
            fix_intrinsics=known_camera is not None,
        )

    summary = model_stats(models[0] if models else None, len(names))
    summary.update(
        num_models=len(models),
        models=[m.num_reg_images() for m in models],
        pairs=len(pairs),
        skipped_images=[n for n, _ in skipped],
        timings=timings,
    )
    summary["mean_reproj_error"] = finite_or_none(summary["mean_reproj_error"])
    tmp = out_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False))
    os.replace(tmp, summary_path)
    return summary
