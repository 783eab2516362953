"""Resume per stage: what each stage's files in OUT were computed from, in ``OUT/stages.json``.

Every stage records, when it starts, the settings it depends on (:func:`stage_settings`) and,
when it ends, that it finished and how long it took. A rerun compares them with its own: the
first stage whose settings changed, or whose files are gone, is redone together with every
stage after it (they are computed from it), and says so; the stages before it keep their files
and their times, which ``summary.json`` reports. ``groupmatch extract``, ``overlap`` and
``group`` follow the same records, so no sequence of commands leaves files in OUT that disagree.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from contextlib import contextmanager
from pathlib import Path

from .config import comatcher_weights, diff_configs
from .errors import GroupmatchError
from .io import atomic_write, prune_matches, remove_outputs
from .tracks import prune_tracks

logger = logging.getLogger("groupmatch")

RECORDS = "stages.json"
STAGES = ("features", "overlap", "grouping", "connecting", "matching", "verification", "mapping")
# the files each stage writes (connecting writes the member pairs' matches into matches.h5)
STAGE_FILES = {
    "features": ("features.h5",),
    "overlap": ("overlap.npy", "overlap.json", "images.txt", "pairs.txt"),
    "grouping": ("groups.json",),
    "connecting": ("tracks.h5", "matches.h5"),
    "matching": ("matches.h5",),
    "verification": ("database.db",),
    "mapping": ("sparse", "summary.json", "report.html", "report"),
}
# written after the stage by whatever shows its results: their absence is no reason to redo it
DERIVED_FILES = {"report.html", "report"}
# settings no stage depends on (image_list: the image names themselves are kept in state.json)
RESUMABLE_KEYS = {"device", "executor.type", "executor.address", "executor.num_cpus", "image_list"}
# matcher settings of the passes alone (the matching stage's, not connecting's), with their off
PASS_SETTINGS = {"rematch_below": 0, "pass_min_overlap": 0.0, "pass_max_overlap": 1.0}
# where the pipeline's grouping reads its input (``groupmatch group`` records its own paths)
PIPELINE_GROUPING_SOURCE = {"overlap": "overlap.npy", "names": "images.txt", "symmetrize": None}


def settings_changed(old: dict, new: dict) -> list[str]:
    """The dotted keys of a stage's settings that differ (``config.diff_configs``); where
    either side is a LightGlue or nearest-neighbour run, the pass options count for nothing
    (they only schedule CoMatcher's passes; such runs recorded them until 2026-12-24)."""

    def without_passes(settings: dict) -> dict:
        matcher = {k: v for k, v in settings["matcher"].items() if k not in PASS_SETTINGS}
        return {**settings, "matcher": matcher}

    types = {s["matcher"].get("type", "comatcher") for s in (old, new) if "matcher" in s}
    if types - {"comatcher"}:
        old, new = without_passes(old), without_passes(new)
    return diff_configs(old, new)


def _pick(config: dict, *keys: str) -> dict:
    """The sections or ``section.key`` entries of a configuration dict, nested as there."""
    out: dict = {}
    for key in keys:
        section, _, name = key.partition(".")
        if name:
            out.setdefault(section, {})[name] = config[section][name]
        else:
            out[section] = config[section]
    return out


def file_digest(path: str | Path) -> str | None:
    """SHA-1 of a file's bytes (None when it cannot be read)."""
    try:
        return hashlib.sha1(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def grouping_settings(params: dict, source: dict) -> dict:
    """The grouping stage's settings: Algorithm 1's parameters (as ``grouping.run`` takes them)
    and where its input was read."""
    keys = ("theta_min", "theta_max", "max_size", "score_norm", "require_covisible")
    return {
        "grouping": {k: params[k] for k in keys if k in params},
        "pairs": {"min_overlap": params["min_overlap"]},
        "source": source,
    }


def names_digest(names: list[str]) -> str:
    """SHA-1 of a list of image names, in order."""
    return hashlib.sha1("\n".join(names).encode("utf-8")).hexdigest()


def stage_settings(config: dict, images: list[str] | None = None) -> dict[str, dict | None]:
    """The settings each stage depends on, from a configuration dict (``Config.to_dict()``) and
    the names of the run's images (features are kept per image, so only the overlap stage and
    those after it depend on the whole list); None for a stage that is not part of such a run.
    Every other key is in ``RESUMABLE_KEYS``."""
    comatcher = config["matcher"]["type"] == "comatcher"
    overlap = _pick(config, "pairs", "seed")
    if config["pairs"]["mode"] != "sequential":  # their settings matter to that mode only
        overlap["pairs"] = {
            k: v for k, v in overlap["pairs"].items() if k not in ("window", "loop_candidates")
        }
    if images is not None:
        overlap["images"] = names_digest(images)
    if config["pairs"]["mode"] == "file" and config["pairs"]["file"]:
        overlap["pairs_file_sha1"] = file_digest(config["pairs"]["file"])
    for key in ("overlap", "overlap_names"):  # a user's co-visibility, by content
        if config["pairs"].get(key):
            overlap[f"{key}_sha1"] = file_digest(config["pairs"][key])
    grouping = grouping_settings(
        {**config["grouping"], "min_overlap": config["pairs"]["min_overlap"]},
        PIPELINE_GROUPING_SOURCE,
    )
    connecting = _pick(config, "matcher", "connecting", "camera", "verification.max_error", "seed")
    # rematching and the pass gate follow the passes: the intra-group pairs do not depend on them
    connecting["matcher"] = {k: v for k, v in config["matcher"].items() if k not in PASS_SETTINGS}
    matcher = dict(config["matcher"])
    for key, off in PASS_SETTINGS.items():  # off: recorded as the runs before the options were
        if matcher.get(key, off) == off or not comatcher:  # no passes: the schedule's options
            matcher.pop(key, None)
    weights = comatcher_weights(matcher["weights"]) if comatcher else matcher["weights"]
    if weights is not None:  # the file's content: a retrained file is matched again
        matcher["weights_sha1"] = file_digest(weights)
    return {
        "features": _pick(config, "features"),
        "overlap": overlap,
        "grouping": grouping if comatcher else None,
        "connecting": connecting if comatcher else None,
        "matching": {"matcher": matcher},
        "verification": _pick(config, "verification", "camera", "seed"),
        "mapping": _pick(config, "mapping", "camera", "seed"),
    }


def reset_peak_memory() -> bool:
    """Reset this process's peak resident memory (Linux: ``/proc/self/clear_refs``); False
    where that cannot be done."""
    try:
        with open("/proc/self/clear_refs", "w") as fd:
            fd.write("5")
        return True
    except OSError:
        return False


def peak_memory_mb() -> float | None:
    """This process's peak resident memory since its start or the last reset, in MB."""
    try:
        with open("/proc/self/status") as fd:
            found = re.search(r"VmHWM:\s+(\d+) kB", fd.read())
    except OSError:
        return None
    return round(int(found.group(1)) / 1024, 1) if found else None


def _fingerprint(paths: list[Path]) -> list:
    """What tells whether files changed: inode, size and mtime_ns of each (None: absent)."""
    out = []
    for path in paths:
        try:
            st = path.stat()
        except OSError:
            out.append(None)
            continue
        out.append([st.st_ino, st.st_size, st.st_mtime_ns])
    return out


class StageRecords:
    """``OUT/stages.json``: per stage, the settings its files were computed with, whether it
    finished and which files it had written then, and its time in seconds (summed over the runs
    that worked on it)."""

    def __init__(self, out_dir: Path | str) -> None:
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / RECORDS
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            data = {}
        self.records: dict[str, dict] = data if isinstance(data, dict) else {}

    def exists(self) -> bool:
        return self.path.is_file()

    def settings(self, stage: str) -> dict | None:
        record = self.records.get(stage)
        return record["settings"] if record else None

    def save(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.path, json.dumps(self.records, indent=1, sort_keys=True) + "\n")

    def _paths(self, stage: str, required: bool = False) -> list[Path]:
        return [
            self.out_dir / name
            for name in STAGE_FILES[stage]
            if not (required and name in DERIVED_FILES)
        ]

    def adopt(self, config: dict, timings: dict | None = None, images: list | None = None) -> None:
        """Records for an OUT written before stages.json existed, whose files all agree with
        its ``config.yaml`` (runs with other settings were refused then) and its images."""
        for stage, settings in stage_settings(config, images).items():
            paths = self._paths(stage, required=True)
            files = [p.name for p in paths if p.exists()]
            if settings is not None and files:
                seconds = float((timings or {}).get(stage, 0.0))
                record = {"settings": settings, "done": True, "seconds": seconds, "files": files}
                self.records[stage] = record
        self.save()

    def stale(self, stage: str, settings: dict) -> str | None:
        """Why the files of ``stage`` cannot be kept for ``settings`` (None: they can)."""
        record = self.records.get(stage)
        paths = self._paths(stage, required=True)
        present = [p.name for p in paths if p.exists()]
        if record is None:
            return f"no record of the settings of {', '.join(present)}" if present else None
        changed = settings_changed(record["settings"], settings)
        if changed == ["images"]:
            return "the images changed"
        if changed:
            return f"settings changed ({', '.join(changed)})"
        # the files it wrote when it finished (connecting may write none: groups of one image)
        made = record.get("files", []) if record.get("done") else []
        if stage == "connecting" and "tracks.h5" in present:
            made = STAGE_FILES[stage]  # a group's tracks without their matches: not done
        missing = [name for name in made if not (self.out_dir / name).exists()]
        return f"{missing[0]} is missing" if missing else None

    def remove(self, stages: list[str] | tuple[str, ...]) -> None:
        """Delete the files and records of ``stages``."""
        remove_outputs(self.out_dir, tuple(name for s in stages for name in STAGE_FILES[s]))
        for stage in stages:
            self.records.pop(stage, None)
        self.save()

    def images_changed(self, changed: set[str]) -> None:
        """After photos were added, removed or replaced (``changed``: the removed and replaced
        ones) every stage after the features is redone, but ``matches.h5`` and ``tracks.h5``
        keep what does not involve a changed photo: the pairs of unchanged images, the groups
        of unchanged images. Connecting and matching then redo only what is missing or was
        matched in another context (``connecting.run``, ``groupwise.run``)."""
        later = [s for s in STAGES if s != "features"]
        matches = self.out_dir / "matches.h5"
        if not (matches.exists() and "matching" in self.records):
            self.remove(later)
            return
        prune_matches(matches, changed)
        if (self.out_dir / "tracks.h5").exists():
            prune_tracks(self.out_dir / "tracks.h5", changed)
        self.remove([s for s in later if s not in ("connecting", "matching")])

    def first_stale(self, settings: dict[str, dict | None]) -> tuple[str, str] | None:
        """The first stage of a run under ``settings`` whose files cannot be kept, and why;
        None when a rerun would redo nothing. Reads only."""
        for stage in STAGES:
            if settings[stage] is not None:
                reason = self.stale(stage, settings[stage])
                if reason:
                    return stage, reason
        return None

    def plan(self, settings: dict[str, dict | None]) -> list[str]:
        """Before a run: find the first stage of this run whose files cannot be kept, remove
        them and those of every later stage, and say so; returns the stages to redo."""
        found = self.first_stale(settings)
        if found is None:
            return []
        stage, reason = found
        i = STAGES.index(stage)
        # an earlier stage writing into a file that goes (connecting: matches.h5) goes too
        going = {name for s in STAGES[i:] for name in STAGE_FILES[s]}
        sharing = [
            j
            for j, earlier in enumerate(STAGES[:i])
            if settings[earlier] is not None and going & set(STAGE_FILES[earlier])
        ]
        i = min(sharing, default=i)
        redo = [s for s in STAGES[i:] if settings[s] is not None]
        logger.info("%s: redoing %s", reason, ", ".join(redo))
        self.remove(STAGES[i:])
        return redo

    def claim(self, stage: str, settings: dict, overwrite: bool) -> None:
        """For a single-stage command: refuse to replace files of ``stage`` that cannot be kept
        for ``settings`` unless ``overwrite``, which redoes the stage and removes the files of
        the stages after it (they were computed from it)."""
        reason = self.stale(stage, settings)
        if not overwrite and reason is None:
            return
        after = STAGES[STAGES.index(stage) :]
        with_files = [s for s in after if any(p.exists() for p in self._paths(s))]
        if with_files and not overwrite:
            raise GroupmatchError(
                f"{self.out_dir}: {reason}, so its {stage} cannot be kept: pass --overwrite to "
                f"redo {stage} (the files of the stages after it are removed too), or choose "
                "another folder"
            )
        if with_files:
            logger.info(
                "%s: redoing %s; removed the files of %s",
                reason or "--overwrite",
                stage,
                ", ".join(with_files),
            )
        self.remove(after)

    @contextmanager
    def run(
        self,
        stage: str,
        settings: dict,
        timings: dict | None = None,
        memory: dict | None = None,
        cpu_timings: dict | None = None,
    ):
        """Around a stage: record it as started with ``settings``; at the end mark it done and
        add its time, unless it found its work already done (its files did not change).
        ``timings[stage]`` becomes the stage's wall time over the runs that computed it,
        ``cpu_timings[stage]`` the CPU time of this process's threads over the same runs (on a
        shared machine, the part of the wall time that the host did not take away), and
        ``memory[stage]`` the peak resident memory of this process during it (MB; None where
        the peak cannot be reset, off Linux)."""
        record = self.records.get(stage)
        paths = self._paths(stage, required=True)
        if (
            record is None
            or settings_changed(record["settings"], settings)
            or not all((self.out_dir / name).exists() for name in record.get("files", []))
        ):  # new, or its files removed since (a changed image list): its time starts anew
            record = self.records[stage] = {
                "settings": settings,
                "done": False,
                "seconds": 0.0,
                "cpu_seconds": 0.0,
            }
            self.save()
        before = _fingerprint(paths)
        measured = reset_peak_memory()
        start, cpu_start = time.perf_counter(), time.process_time()

        def add_time() -> None:
            # a record of an earlier version has no CPU time for the time it holds: unknown
            cpu = record.get("cpu_seconds", None if record["seconds"] else 0.0)
            record["seconds"] = round(record["seconds"] + time.perf_counter() - start, 3)
            if cpu is not None:
                record["cpu_seconds"] = round(cpu + time.process_time() - cpu_start, 3)

        try:
            yield record
        except BaseException:
            add_time()
            self.save()
            raise
        if not record["done"] or _fingerprint(paths) != before:
            add_time()
        record["done"] = True
        record["files"] = [p.name for p in paths if p.exists()]
        self.save()
        if timings is not None:
            timings[stage] = record["seconds"]
        if cpu_timings is not None:
            cpu_timings[stage] = record.get("cpu_seconds")
        if memory is not None:
            memory[stage] = peak_memory_mb() if measured else None
