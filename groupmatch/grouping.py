"""Image grouping: Algorithm 1 of CoMatcher (CVPR 2025) on a co-visibility graph.

The overlap matrix ``O`` (N, N) in [0, 1] estimates how much images i and j see of each other. It
is read as a weighted undirected graph: nodes are images, an edge joins i and j when
``O[i, j] > min_overlap`` (strictly), with weight ``O[i, j]``. The matrix must be symmetric;
:func:`validate_overlap` decides what to do with an asymmetric one (``symmetrize``):

- ``"error"`` (what ``groupmatch group --overlap`` uses): an asymmetry above ``atol`` (max abs
  difference off the diagonal) is an error; a smaller one, above float noise, gives a warning and
  is averaged away, ``(O + O.T) / 2``;
- ``"mean"``: ``(O + O.T) / 2`` silently;
- ``"max"``: ``max(O[i, j], O[j, i])`` silently, for overlaps that are asymmetric by nature (the
  fraction of the pixels of i visible in j); :func:`group_images` reads its input this way.

The diagonal is ignored (set to 0).

Algorithm 1, with ``d(v)`` the degree of v in the whole graph::

    while an image is unassigned:
        start a group with the unassigned image of largest degree
        while the group has fewer than max_size members:
            for every unassigned v with an edge to every member (require_covisible):
                score(v) = sum(O[v, u] for members u with an edge to v) / norm(v)
            C = {v : theta_min < score(v) < theta_max}
            if C is empty: stop growing
            add the candidate of highest score

``score_norm="degree"`` is the paper as printed, ``norm(v) = d(v)``: a first candidate then
scores at most ``1 / d(v)`` and never passes ``theta_min = 0.3`` once ``d(v) >= 4``, so dense
graphs give groups of one. ``score_norm="group"`` (default) divides by the number of members v
has an edge to: the mean co-visibility between v and its neighbours in the group, in [0, 1].
With ``require_covisible`` (default) every pair of members has an edge, as Algorithm 1 states;
``require_covisible=False`` admits a candidate with an edge to one member only.

Ties are broken deterministically: a seed is the unassigned image of largest degree, then largest
strength (sum of its edge weights), then smallest index; a candidate is the one of highest score,
then smallest index. Scores are computed in float64 from the (symmetrised) matrix.
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import networkx as nx
import numpy as np

from .errors import GroupmatchError
from .io import atomic_write
from .text import plural

logger = logging.getLogger(__name__)

default_params = {
    "theta_min": 0.3,
    "theta_max": 0.7,
    "max_size": 4,
    # Overlaps at or below 10% are retrieval noise rather than co-visibility; an edge this weak
    # could only join a group through a stronger one under "group" norm anyway (theta_min 0.3).
    "min_overlap": 0.1,
    "score_norm": "group",
    # Algorithm 1 asks the members of a group to be co-visible with each other: a candidate
    # needs an edge to every member. False: an edge to one member is enough (the score still
    # averages over the members it has an edge to).
    "require_covisible": True,
}
SCORE_NORMS = ("degree", "group")
SYMMETRIZE_MODES = ("error", "mean", "max")
_NOISE = 1e-8  # asymmetry below this is float noise and is averaged away silently


def validate_overlap(
    overlap: np.ndarray,
    names: Sequence[str] | None = None,
    source: str = "overlap matrix",
    symmetrize: str = "error",
    atol: float = 1e-3,
) -> np.ndarray:
    """Check an overlap matrix and return it as a symmetric float64 (N, N) copy, zero diagonal.

    Raises GroupmatchError, with a one-line message naming ``source``, for a matrix that is not
    2-D square or empty, not numeric, holds NaN/inf or values outside [0, 1], is asymmetric beyond
    ``atol`` with ``symmetrize="error"``, or for ``names`` of the wrong length or with duplicates.
    """
    if symmetrize not in SYMMETRIZE_MODES:
        raise ValueError(f"symmetrize must be one of {SYMMETRIZE_MODES}, got {symmetrize!r}")
    arr = np.asarray(overlap)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise GroupmatchError(
            f"{source}: the overlap matrix must be 2-D and square (N, N), got shape {arr.shape}"
        )
    if arr.shape[0] == 0:
        raise GroupmatchError(f"{source}: the overlap matrix is empty (0 images)")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise GroupmatchError(
            f"{source}: the overlap matrix must be numeric, got dtype {arr.dtype}"
        )
    arr = arr.astype(np.float64)  # a copy
    n = arr.shape[0]
    np.fill_diagonal(arr, 0.0)
    if not np.isfinite(arr).all():
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise GroupmatchError(
            f"{source}: the overlap matrix holds NaN or inf (first at [{i}, {j}]): "
            "values must be in [0, 1]"
        )
    if arr.min() < 0 or arr.max() > 1:
        bad = np.argwhere((arr < 0) | (arr > 1))[0]
        raise GroupmatchError(
            f"{source}: overlap values must be in [0, 1], got {arr[tuple(bad)]:.6g} at "
            f"[{bad[0]}, {bad[1]}]"
        )
    if names is not None:
        if len(names) != n:
            raise GroupmatchError(
                f"{source}: {len(names)} image names for a {n}x{n} overlap matrix: give one name "
                "per row"
            )
        dup = [name for name, count in Counter(names).items() if count > 1]
        if dup:
            raise GroupmatchError(f"{source}: image name {dup[0]!r} appears more than once")
    asym = float(np.abs(arr - arr.T).max())
    if symmetrize == "max":
        return np.maximum(arr, arr.T)
    if symmetrize == "error":
        if asym > atol:
            i, j = np.unravel_index(np.argmax(np.abs(arr - arr.T)), arr.shape)
            raise GroupmatchError(
                f"{source}: the overlap matrix is not symmetric (|O[{i},{j}] - O[{j},{i}]| = "
                f"{asym:.3g} > {atol:g}): symmetrise it, e.g. (O + O.T) / 2"
            )
        if asym > _NOISE:
            logger.warning(
                "%s: the overlap matrix is slightly asymmetric (max diff %.3g); using "
                "(O + O.T) / 2",
                source,
                asym,
            )
    return (arr + arr.T) / 2


def validate_params(
    theta_min: float = default_params["theta_min"],
    theta_max: float = default_params["theta_max"],
    max_size: int = default_params["max_size"],
    min_overlap: float = default_params["min_overlap"],
    score_norm: str = default_params["score_norm"],
    require_covisible: bool = default_params["require_covisible"],
) -> None:
    """Raise GroupmatchError for grouping parameters that make no sense."""
    for key, value in (
        ("theta_min", theta_min),
        ("theta_max", theta_max),
        ("min_overlap", min_overlap),
    ):
        if not isinstance(value, (int, float, np.floating, np.integer)) or not 0 <= value <= 1:
            raise GroupmatchError(f"{key} must be a number in [0, 1], got {value!r}")
    if theta_min >= theta_max:
        raise GroupmatchError(
            f"theta_min ({theta_min:g}) must be smaller than theta_max ({theta_max:g})"
        )
    if isinstance(max_size, bool) or not isinstance(max_size, (int, np.integer)) or max_size < 1:
        raise GroupmatchError(f"max_size must be an integer >= 1, got {max_size!r}")
    if score_norm not in SCORE_NORMS:
        raise GroupmatchError(
            f"score_norm must be one of {', '.join(SCORE_NORMS)}, got {score_norm!r}"
        )
    if not isinstance(require_covisible, (bool, np.bool_)):
        raise GroupmatchError(f"require_covisible must be true or false, got {require_covisible!r}")


def build_graph(
    overlap: np.ndarray, min_overlap: float = default_params["min_overlap"]
) -> nx.Graph:
    """Co-visibility graph of a symmetric (N, N) overlap: nodes 0..N-1, an edge where O > T.

    Edge attribute ``weight`` is ``O[i, j]``; only the upper triangle is read, the diagonal never.
    """
    overlap = np.asarray(overlap, dtype=np.float64)
    graph = nx.Graph()
    graph.add_nodes_from(range(overlap.shape[0]))
    ii, jj = np.nonzero(np.triu(overlap > min_overlap, k=1))
    graph.add_weighted_edges_from(
        (int(i), int(j), float(overlap[i, j])) for i, j in zip(ii, jj, strict=True)
    )
    return graph


def group_images_with_scores(
    overlap: np.ndarray,
    theta_min: float = default_params["theta_min"],
    theta_max: float = default_params["theta_max"],
    max_size: int = default_params["max_size"],
    min_overlap: float = default_params["min_overlap"],
    score_norm: str = default_params["score_norm"],
    require_covisible: bool = default_params["require_covisible"],
) -> tuple[list[list[int]], list[list[float]]]:
    """Algorithm 1 with its trace: the groups and, per member, its score when it was added.

    ``overlap`` (N, N) is read as ``max(O[i, j], O[j, i])``. Groups come in creation order,
    members in the order they were added; the seed of each group has score NaN.
    """
    validate_params(theta_min, theta_max, max_size, min_overlap, score_norm, require_covisible)
    if np.shape(overlap) == (0, 0):
        return [], []
    overlap = validate_overlap(overlap, symmetrize="max")
    graph = build_graph(overlap, min_overlap)
    n = overlap.shape[0]
    degree = np.array([graph.degree(v) for v in range(n)], dtype=np.int64)
    strength = np.where(overlap > min_overlap, overlap, 0.0).sum(1)
    seed_order = sorted(range(n), key=lambda v: (-degree[v], -strength[v], v))

    assigned = np.zeros(n, dtype=bool)
    groups: list[list[int]] = []
    scores: list[list[float]] = []
    for seed in seed_order:
        if assigned[seed]:
            continue
        assigned[seed] = True
        group, group_scores = [seed], [math.nan]
        # Per unassigned neighbour of the group: (sum of weights to members, number of them).
        frontier: dict[int, list[float]] = {}
        while len(group) < max_size:
            for v in graph.adj[group[-1]]:
                if not assigned[v]:
                    acc = frontier.setdefault(v, [0.0, 0])
                    acc[0] += overlap[v, group[-1]]
                    acc[1] += 1
            best, best_score = -1, -math.inf
            for v in sorted(frontier):
                total, count = frontier[v]
                if require_covisible and count < len(group):
                    continue
                score = total / (degree[v] if score_norm == "degree" else count)
                if theta_min < score < theta_max and score > best_score:
                    best, best_score = v, score
            if best < 0:
                break
            assigned[best] = True
            del frontier[best]
            group.append(best)
            group_scores.append(float(best_score))
        groups.append(group)
        scores.append(group_scores)
    return groups, scores


def group_images(
    overlap: np.ndarray,
    theta_min: float = default_params["theta_min"],
    theta_max: float = default_params["theta_max"],
    max_size: int = default_params["max_size"],
    min_overlap: float = default_params["min_overlap"],
    score_norm: str = default_params["score_norm"],
    require_covisible: bool = default_params["require_covisible"],
) -> list[list[int]]:
    """Partition images 0..N-1 into groups by Algorithm 1 (see the module docstring)."""
    return group_images_with_scores(
        overlap, theta_min, theta_max, max_size, min_overlap, score_norm, require_covisible
    )[0]


def summarize_groups(groups: Sequence[Sequence]) -> str:
    """One line: number of groups and images, and the histogram of group sizes."""
    sizes = Counter(len(g) for g in groups)
    hist = " ".join(f"{size}:{sizes[size]}" for size in sorted(sizes))
    n_images = sum(len(g) for g in groups)
    return (
        f"{plural(len(groups), 'group')} of {plural(n_images, 'image')}; "
        f"sizes (size:count) {hist or '-'}"
    )


def write_groups(
    path: Path | str, groups: Sequence[Sequence[str]], params: dict, replace: bool = True
) -> Path:
    """Write ``groups.json``: ``{"params": {...}, "groups": [[name, ...], ...]}``, atomically.

    Without ``replace``, an existing file that holds anything else is a GroupmatchError (and is
    left as it was); one with the same content is left alone."""
    path = Path(path)
    data = {"params": dict(params), "groups": [[str(name) for name in g] for g in groups]}
    text = json.dumps(data, indent=1) + "\n"
    if not replace and path.exists():
        try:
            same = path.read_text() == text
        except (OSError, UnicodeDecodeError):
            same = False
        if same:
            return path
        raise GroupmatchError(
            f"{path} exists and holds something else (other groups, or not a groups file): "
            "pass --overwrite to replace it, or -o another file"
        )
    atomic_write(path, text)
    return path


def read_groups(path: Path | str) -> tuple[list[list[str]], dict]:
    """Read ``groups.json``: (groups as lists of image names, the parameters that made them).

    A missing or malformed file, or an image in two groups, gives a GroupmatchError.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise GroupmatchError(
            f"groups file {path} does not exist: run 'groupmatch group'"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GroupmatchError(f"groups file {path} cannot be read: {exc}") from None
    groups = data.get("groups") if isinstance(data, dict) else None
    params = data.get("params", {}) if isinstance(data, dict) else None
    if (
        not isinstance(groups, list)
        or not isinstance(params, dict)
        or not all(isinstance(g, list) and all(isinstance(s, str) for s in g) for g in groups)
    ):
        raise GroupmatchError(
            f"groups file {path} is malformed: expected "
            '{"params": {...}, "groups": [["name", ...], ...]}'
        )
    seen = Counter(name for g in groups for name in g)
    dup = [name for name, count in seen.items() if count > 1]
    if dup:
        raise GroupmatchError(f"groups file {path}: image {dup[0]!r} is in more than one group")
    return groups, params


def read_names(path: Path | str) -> list[str]:
    """Image names, one a line (surrounding whitespace and blank lines ignored)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise GroupmatchError(f"names file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GroupmatchError(f"names file {path} cannot be read: {exc}") from None
    return [line.strip() for line in text.splitlines() if line.strip()]


def load_overlap(path: Path | str) -> np.ndarray:
    """Load an overlap matrix from a ``.npy`` file (no pickles); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise GroupmatchError(f"overlap file {path} does not exist")
    fix = "not real numbers: save the N x N matrix as floats, np.save(path, m.astype(np.float32))"
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # a mangled header raises many kinds (ValueError, TokenError, ...)
        # numpy calls anything without the .npy header a pickle; neither is ever unpickled
        if "Object arrays" in str(exc) or path.read_bytes()[:1] == b"\x80":
            raise GroupmatchError(f"overlap file {path} holds Python objects, {fix}") from None
        reason = "not a .npy file" if "pickle" in str(exc) else f"{type(exc).__name__}: {exc}"
        raise GroupmatchError(
            f"overlap file {path} cannot be read as a .npy array ({reason})"
        ) from None
    if not isinstance(arr, np.ndarray):  # an .npz archive
        raise GroupmatchError(f"overlap file {path} is not a single .npy array")
    if arr.dtype.kind not in "biuf":
        what = "complex numbers" if arr.dtype.kind == "c" else f"{arr.dtype} values"
        raise GroupmatchError(f"overlap file {path} holds {what}, {fix}")
    return arr


def run(
    overlap_path: Path | str,
    names_path: Path | str | None,
    output_path: Path | str,
    symmetrize: str = "error",
    replace: bool = True,
    **params,
) -> Path:
    """``groupmatch group``: group the images of an overlap matrix and write ``groups.json``.

    ``params`` are those of :func:`group_images` (missing ones take :data:`default_params`).
    Without a names file the images are named "0".."N-1". The matrix is checked strictly
    (``symmetrize="error"``) unless told otherwise. ``replace``: as :func:`write_groups`.
    """
    unknown = set(params) - set(default_params)
    if unknown:
        raise TypeError(f"unknown grouping parameters {sorted(unknown)}")
    params = {**default_params, **params}
    validate_params(**params)
    overlap = load_overlap(overlap_path)
    names = None if names_path is None else read_names(names_path)
    overlap = validate_overlap(overlap, names, str(overlap_path), symmetrize=symmetrize)
    if names is None:
        names = [str(i) for i in range(overlap.shape[0])]
    groups = group_images(overlap, **params)
    return write_groups(output_path, [[names[i] for i in g] for g in groups], params, replace)
