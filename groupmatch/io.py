"""HDF5 files between stages, in hloc's layout.

``features.h5``: one group per image name (a relative path; ``/`` makes nested groups, as hloc)::

    keypoints    (N, 2) float32  pixel coordinates in the original image, COLMAP's convention:
                                 the centre of the top-left pixel is (0.5, 0.5)
    descriptors  (D, N) float32  transposed, as hloc stores them
    scores       (N,)   float32
    image_size   (2,)   int64    (width, height) of the original image

``matches.h5``: one group per pair, named ``names_to_pair(name0, name1)``::

    matches0           (N0,) int32    index into image 1's keypoints, or -1
    matching_scores0   (N0,) float32

Writers go through :func:`atomic_h5`, which writes a temporary copy and renames it, so a killed
run never leaves a half-written file in place.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shlex
import shutil
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from .errors import GroupmatchError

FEATURE_KEYS = ("keypoints", "descriptors", "scores", "image_size")


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's pair key: the two names, their slashes replaced by dashes, joined by ``/``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


# errors of the file system rather than of the file: no space, quota, read-only, I/O, permission
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EACCES, errno.EFBIG}


def os_errno(exc: OSError) -> int | None:
    """The errno of an OSError; h5py's carry it only in their message."""
    if exc.errno:
        return exc.errno
    found = re.search(r"errno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


def write_error(path: Path | str, exc: OSError) -> GroupmatchError:
    """The one-line error (exit 1) for an OS error while writing ``path``: the errno's text and
    what to do."""
    code = os_errno(exc)
    reason = os.strerror(code) if code else str(exc).splitlines()[0]
    return GroupmatchError(
        f"cannot write {path}: {reason}: free some space or choose another folder, then rerun "
        "the same command (the work finished so far is kept)",
        exit_code=1,
    )


@contextlib.contextmanager
def atomic_h5(path: Path | str) -> Iterator[h5py.File]:
    """Open ``path`` for appending through a temporary copy; rename it into place on success.
    An OS error (a full disk) removes the copy and is a :func:`write_error`."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        tmp.unlink()
    try:
        if path.exists():
            shutil.copyfile(path, tmp)
        with h5py.File(tmp, "a") as fd:
            yield fd
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if os_errno(exc) not in WRITE_ERRNOS:
            raise
        raise write_error(path, exc) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


LOCK = ".lock"


@contextlib.contextmanager
def output_lock(
    out_dir: Path | str, hint: str = "wait for it to end, or choose another output folder"
) -> Iterator[Path]:
    """Hold ``OUT/.lock`` for a run: a second run on the same OUT gets a GroupmatchError
    naming the holder's pid and ``hint``, and touches nothing. The lock is the kernel's
    (``fcntl.flock``), so a run killed with SIGKILL leaves a file that blocks no one. Not
    reentrant: a process that holds OUT's lock is refused it a second time."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise GroupmatchError(
            f"{out_dir} is in use by another groupmatch run (pid {holder}): {hint}"
        ) from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # releases the lock


def atomic_write(path: Path | str, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` through a temporary name and a rename; a failure leaves
    neither a half-written file nor the temporary, and is a GroupmatchError naming the file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(path, exc) from None
    return path


def own_files(out_dir: Path, manifest: str) -> set[str] | None:
    """The files an earlier run of a tool wrote into ``out_dir``, as its ``manifest`` (a JSON
    ``{"files": [...]}`` in the folder) lists them (None: no readable manifest)."""
    try:
        files = json.loads((out_dir / manifest).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return set(files) if all(isinstance(f, str) for f in files) else None


def claim_folder(out_dir: Path, files: list[str], manifest: str, tool: str, what: str) -> None:
    """Make ``out_dir`` ready for ``files`` (relative names) of ``tool`` (``synth``,
    ``frames``): refuse a file, or a folder holding anything an earlier run of the tool did not
    write (its ``manifest`` lists what it wrote); remove only that earlier output's files this
    run does not rewrite, then record ``files`` (before they are written, so a cut-short run
    is still the tool's). ``what`` names the folder's use in the messages (``the scene``)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise GroupmatchError(f"{out_dir} is a file: choose a folder (new or empty) for {what}")
    found = sorted(p.relative_to(out_dir).as_posix() for p in out_dir.rglob("*"))
    own = own_files(out_dir, manifest) or set()
    own_dirs = {parent.as_posix() for f in own for parent in Path(f).parents} - {"."}
    ours = own | own_dirs | {manifest, f"{manifest}.tmp"}
    foreign = [f for f in found if f not in ours]
    if foreign:
        names = [f for f in foreign if not (out_dir / f).is_dir()]
        count = f"{len(names)} file(s)" if names else f"{len(foreign)} folder(s)"
        raise GroupmatchError(
            f"{out_dir} holds {count} that {tool} did not write, e.g. "
            f"{out_dir / (names or foreign)[0]}: choose a new or empty folder (nothing was changed)"
        )
    inside = out_dir.resolve()  # an edited manifest reaches no file outside the folder
    for name in sorted(own - set(files)):
        if (out_dir / name).resolve().is_relative_to(inside):
            (out_dir / name).unlink(missing_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / manifest, json.dumps({"files": sorted(files)}, indent=1) + "\n")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def remove_outputs(out_dir: Path, names: tuple[str, ...] | list[str]) -> None:
    """Delete the named files of groupmatch (and their temporaries) from ``out_dir``, nothing
    else."""
    for name in names:
        for suffix in ("", ".tmp"):
            _remove(Path(out_dir) / f"{name}{suffix}")


def check_output_file(path: Path | str, what: str, make_parents: bool = False) -> Path:
    """Refuse, before any work, an output path that cannot take a file: a folder, a missing
    parent (unless ``make_parents``: then the nearest existing one), one that is a file or is
    read-only. ``what`` names the path in the message, e.g. ``"-o"``."""
    path = Path(path)
    if path.is_dir():
        raise GroupmatchError(
            f"{what} {path} is a folder: give a file name in it, e.g. {path}/NAME"
        )
    parent = path.parent
    while make_parents and not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise GroupmatchError(
            f"{what} {path}: {parent} is a file, not a folder: choose another path"
        )
    if not parent.is_dir():
        raise GroupmatchError(
            f"{what} {path}: the folder {parent} does not exist: create it or choose another path"
        )
    if not os.access(parent, os.W_OK):
        raise GroupmatchError(
            f"{what} {path}: the folder {parent} is not writable: choose another path"
        )
    return path


def _walk_groups(fd: h5py.File, required: tuple[str, ...]) -> list[str]:
    names: list[str] = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and all(k in obj for k in required):
            names.append(name)

    fd.visititems(visit)
    return names


def list_feature_names(path: Path | str) -> list[str]:
    """Names of the images stored in a features file, sorted; empty if the file does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    with h5py.File(path, "r") as fd:
        return sorted(_walk_groups(fd, FEATURE_KEYS))


def features_digest(path: Path | str, names: list[str]) -> str:
    """SHA-1 of the features of ``names``, in that order: every dataset's name, dtype, shape
    and bytes, not the attributes (the photo's size and time that the features stage records
    change when a folder is copied, the features do not)."""
    digest = hashlib.sha1()
    with h5py.File(path, "r") as fd:
        for name in names:
            grp = fd[name]
            digest.update(name.encode() + b"\0")
            for key in sorted(grp.keys()):
                data = np.ascontiguousarray(grp[key][()])
                digest.update(f"{key}:{data.dtype.str}:{data.shape}".encode())
                digest.update(data.tobytes())
    return digest.hexdigest()


def write_features(fd: h5py.File, name: str, features: dict[str, np.ndarray]) -> None:
    """Write one image's features into an open file; ``descriptors`` are given as (N, D)."""
    if name in fd:
        del fd[name]
    grp = fd.create_group(name)
    kpts = np.asarray(features["keypoints"], np.float32).reshape(-1, 2)
    desc = np.asarray(features["descriptors"], np.float32)
    if desc.shape[0] != len(kpts):
        raise ValueError(f"descriptors {desc.shape} do not match {len(kpts)} keypoints")
    grp.create_dataset("keypoints", data=kpts)
    grp.create_dataset("descriptors", data=desc.T.copy())
    grp.create_dataset("scores", data=np.asarray(features["scores"], np.float32).reshape(-1))
    grp.create_dataset("image_size", data=np.asarray(features["image_size"], np.int64))
    for key in ("scales", "orientations"):
        if key in features:
            grp.create_dataset(key, data=np.asarray(features[key], np.float32).reshape(-1))


def read_features(path: Path | str, name: str) -> dict[str, np.ndarray]:
    """One image's features; ``descriptors`` come back as (N, D), ``image_size`` as (w, h)."""
    with h5py.File(path, "r") as fd:
        grp = fd[name]
        out = {k: grp[k][()] for k in grp.keys()}
    out["descriptors"] = out["descriptors"].T.copy()
    return out


def write_matches(
    fd: h5py.File,
    name0: str,
    name1: str,
    matches0: np.ndarray,
    scores0: np.ndarray,
    context: str | None = None,
) -> None:
    """Write the matches of one pair into an open file (hloc layout). ``context``: what else
    the matches depend on (the group of a connecting or CoMatcher pass), kept as the pair's
    ``context`` attribute; none for a pair matched on its own."""
    key = names_to_pair(name0, name1)
    if key in fd:
        del fd[key]
    grp = fd.create_group(key)
    grp.create_dataset("matches0", data=np.asarray(matches0, np.int32))
    grp.create_dataset("matching_scores0", data=np.asarray(scores0, np.float32))
    if context is not None:
        grp.attrs["context"] = context


def find_pair(fd: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """The key under which a pair is stored and whether it is stored as (name1, name0)."""
    for key, reverse in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True)):
        if key in fd and "matches0" in fd[key]:
            return key, reverse
    return None


def read_matches(path: Path | str, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """Matches of a pair as (K, 2) int indices (image 0, image 1) and (K,) scores.

    Works whichever order the pair was stored in; a pair that is not stored gives an error.
    """
    return read_matches_of_pairs(path, [(name0, name1)])[0]


def read_matches_of_pairs(
    path: Path | str, pairs: list[tuple[str, str]]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`read_matches` for many pairs, opening the file once."""
    out = []
    if not pairs:  # nothing to read: the file need not exist
        return out
    with h5py.File(path, "r") as fd:
        for name0, name1 in pairs:
            found = find_pair(fd, name0, name1)
            if found is None:
                raise KeyError(f"pair {name0} {name1} is not in {path}")
            key, reverse = found
            m0 = fd[key]["matches0"][()]
            s0 = fd[key]["matching_scores0"][()]
            valid = m0 > -1
            idx = np.stack([np.flatnonzero(valid), m0[valid]], -1).astype(np.int64)
            if reverse:
                idx = idx[:, ::-1].copy()
            out.append((idx, s0[valid].astype(np.float32)))
    return out


def list_pairs_in_matches(path: Path | str) -> set[str]:
    """The pair keys stored in a matches file (empty if it does not exist)."""
    path = Path(path)
    if not path.exists():
        return set()
    with h5py.File(path, "r") as fd:
        return set(_walk_groups(fd, ("matches0",)))


def pair_contexts(path: Path | str) -> dict[str, str | None]:
    """The ``context`` of every pair stored in a matches file (None: matched on its own)."""
    path = Path(path)
    if not path.exists():
        return {}
    with h5py.File(path, "r") as fd:
        return {
            key: (str(fd[key].attrs["context"]) if "context" in fd[key].attrs else None)
            for key in _walk_groups(fd, ("matches0",))
        }


def delete_pairs(path: Path | str, keys) -> int:
    """Delete the pairs ``keys`` (pair keys) from a matches file; returns how many were there."""
    stored = list_pairs_in_matches(path)
    gone = [k for k in keys if k in stored]
    if gone:
        with atomic_h5(path) as fd:
            for key in gone:
                del fd[key]
    return len(gone)


def prune_matches(path: Path | str, names: set[str] | list[str]) -> int:
    """Delete from ``matches.h5`` every pair with one of ``names``, or matched in the context
    of a group that holds one (a CoMatcher pass reads all its group's tracks); returns how
    many."""
    names = set(names)
    keys = {n.replace("/", "-") for n in names}

    def involved(key: str, context: str | None) -> bool:
        group = json.loads(context).get("group", []) if context else []
        return bool(set(key.split("/")) & keys or names.intersection(group))

    return delete_pairs(path, [k for k, c in pair_contexts(path).items() if involved(k, c)])


def read_pairs(path: Path | str) -> list[tuple[str, str]]:
    """hloc's pairs file: one ``name0 name1`` a line (names with spaces in shell quotes)."""
    pairs = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            parts = shlex.split(line) if ("'" in line or '"' in line) else line.split()
        except ValueError:
            parts = []
        if len(parts) != 2:
            raise ValueError(f"{path}: expected 'name0 name1' per line, got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


def _quote(name: str) -> str:
    return shlex.quote(name) if any(c.isspace() or c in "'\"" for c in name) else name


def write_pairs(path: Path | str, pairs: list[tuple[str, str]]) -> None:
    """Write hloc's pairs file atomically; names with white space or quotes are shell-quoted
    (hloc itself cannot read such names)."""
    atomic_write(path, "".join(f"{_quote(a)} {_quote(b)}\n" for a, b in pairs))
