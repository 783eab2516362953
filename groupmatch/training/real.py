"""Training source: groups of real photos labelled from a scene's reference geometry.

No real set has depth maps, so the labels come from the sparse reference points of
``groupmatch.reference`` (``reference.h5``, triangulated with the ground-truth cameras, or a
COLMAP model):

- a keypoint within ``depth_px`` of a reference point's projection in its own image (a point
  that image observes) has known depth;
- its point projected into another view gives a match (the nearest keypoint within
  ``match_px``), or unmatched when that view observes the point and no keypoint lies within
  ``unmatched_px``, or when the point falls outside that view;
- a keypoint whose whole epipolar segment in the other view (between its image's depth bounds)
  passes no keypoint of that view within ``unmatched_px`` is unmatched;
- with ``occlusion_ratio``, a keypoint whose point falls inside the other view, which does not
  observe it, is unmatched when that view's points around it (within ``occlusion_px``) lie
  nearer by that factor: the point is hidden behind the surface the view sees there (the back
  of an object seen from its front, which looks alike on a symmetric object);
- a pair both sides of which speak must agree, each keypoint is in at most one match, and the
  local transfer between the views (fitted to the points both observe) must not stretch one
  direction over ``max_stretch`` times the other: on grazing surfaces and at depth edges a pixel
  of detection error is several in the other view, and depth labels disagree there; the rest
  is ignored (-2).

Groups: a target with 2-4 sources whose co-visibility with it (``tracks.track_covisibility`` of
the reference points, the pipeline's definition) lies in ``overlap``; the sources' tracks are
built as inference builds them (``records.inference_tracks``). One cache ``groups.pt`` per
scene, in :mod:`.records`' layout (``kind`` "real", per-image ``cameras``, ``R``, ``t``).
Scenes are split by name (``data.real.train_scenes`` / ``val_scenes``).
"""

from __future__ import annotations

import functools
import logging
import zlib
from pathlib import Path

import numpy as np
import pycolmap
import torch
from scipy.spatial import cKDTree

from .. import retrieval
from ..errors import GroupmatchError
from ..features import extract
from ..io import list_feature_names, read_features, read_pairs
from ..reference import (
    REFERENCE,
    add_triangulated,
    colmap_reference,
    default_colmap,
    default_reference,
    gt_reference,
    normalized,
    point_ids_per_image,
    project,
    read_reference,
    reference_covisibility,
)
from .config import default_real
from .records import (
    CACHE,
    camera_record,
    feature_record,
    inference_tracks,
    label_group,
    lookalike_groups,
    pick_groups,
    save_atomic,
)

logger = logging.getLogger("groupmatch")
UNKNOWN, UNMATCHED = -2, -1
PARTIAL = "groups.partial.pt"  # the groups labelled so far (label_groups)
# the data.real settings a label depends on (a partial cache of other settings is not resumed)
LABEL_SETTINGS = (
    "features", "depth_px", "match_px", "unmatched_px", "depth_margin", "segment_samples",
    "max_stretch", "occlusion_ratio", "occlusion_px",
)  # fmt: skip
# the data.real settings the groups depend on beyond the labels
GROUP_SETTINGS = ("groups_per_target", "max_groups", "lookalikes", "lookalike_max_covisibility")


class View:
    """One image of a scene for labelling: keypoints (N, 2), camera and pose, the reference
    point of each keypoint (N,) (-1: none), the points it observes (bool over all points)
    and its depth bounds; ``X`` (P, 3) the reference points. ``lifted`` (N, 3): each keypoint
    with a point, on its own ray at that point's depth (NaN for the others)."""

    def __init__(self, kpts, camera, R, t, point, observes, bounds, X):
        self.X = X
        self.kpts = np.asarray(kpts, np.float64)
        self.camera, self.R, self.t = camera, np.asarray(R), np.asarray(t)
        self.point, self.observes, self.bounds = point, observes, bounds
        self.size = (int(camera.width), int(camera.height))
        self.extent = _normalized_extent(camera)
        self.lifted = np.full((len(self.kpts), 3), np.nan)
        has = np.flatnonzero(point >= 0)
        if len(has):
            z = (X[point[has]] @ self.R.T + self.t)[:, 2]
            xn = normalized(camera, self.kpts[has])
            self.lifted[has] = (np.c_[xn, np.ones(len(has))] * z[:, None] - self.t) @ self.R

    @functools.cached_property
    def seen(self) -> tuple[cKDTree | None, np.ndarray]:
        """The points this view observes: a tree of their pixels and their depths (S,)."""
        uv, z = project(self.camera, self.R, self.t, self.X[self.observes])
        ok = np.isfinite(uv).all(1)
        return (cKDTree(uv[ok]) if ok.any() else None), z[ok]


def occluded(view: View, uv: np.ndarray, z: np.ndarray, radius: float, ratio: float) -> np.ndarray:
    """(Q,) bool: pixels ``uv`` (Q, 2) of ``view`` at depths ``z`` (Q,) lie behind the surface
    it sees there: the median depth of its observed points within ``radius`` px (the nearest
    three, at least two of them) is below z / ratio."""
    tree, depth = view.seen
    if tree is None or len(uv) == 0:
        return np.zeros(len(uv), bool)
    d, nn = tree.query(uv, k=min(3, len(depth)), distance_upper_bound=radius)
    d, nn = d.reshape(len(uv), -1), nn.reshape(len(uv), -1)
    near = np.isfinite(d)
    around = np.where(near, depth[np.where(near, nn, 0)], np.nan)
    enough = near.sum(1) >= 2
    out = np.zeros(len(uv), bool)
    out[enough] = np.nanmedian(around[enough], axis=1) < z[enough] / ratio
    return out


def keypoint_points(kpts: np.ndarray, uv: np.ndarray, ids: np.ndarray, max_px: float) -> np.ndarray:
    """Per keypoint (N,) the id of the point whose projection uv (P, 2) is its mutual nearest
    within ``max_px``, or -1."""
    out = np.full(len(kpts), -1, np.int64)
    ok = np.isfinite(uv).all(1)
    if not ok.any() or len(kpts) == 0:
        return out
    uv, ids = uv[ok], ids[ok]
    d, nn = cKDTree(kpts).query(uv, distance_upper_bound=max_px)
    hit = np.isfinite(d)
    back = cKDTree(uv).query(kpts[nn[hit]])[1]
    mutual = back == np.flatnonzero(hit)
    out[nn[hit][mutual]] = ids[hit][mutual]
    return out


def _inside(uv: np.ndarray, size) -> np.ndarray:
    w, h = size
    with np.errstate(invalid="ignore"):
        return (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def _normalized_extent(camera: pycolmap.Camera) -> float:
    """The largest |x|, |y| of the image border in normalized coordinates (with a margin): a
    guard against distortion models that fold far-away points back into the image."""
    w, h = camera.width, camera.height
    s = np.linspace(0, 1, 17)
    border = np.concatenate(
        [np.c_[s * w, 0 * s], np.c_[s * w, 0 * s + h], np.c_[0 * s, s * h], np.c_[0 * s + w, s * h]]
    )
    return 1.2 * float(np.abs(normalized(camera, border)).max())


def _project_guarded(view: View, X: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of X in ``view``; NaN behind it or well outside its field of view."""
    Xc = X @ view.R.T + view.t
    uv = np.full((len(X), 2), np.nan)
    front = Xc[:, 2] > 1e-9
    xn = Xc[front, :2] / Xc[front, 2:]
    lim = view.extent
    ok = np.zeros(len(X), bool)
    ok[np.flatnonzero(front)[(np.abs(xn) <= lim).all(1)]] = True
    if ok.any():
        uv[ok] = view.camera.img_from_cam(Xc[ok])
    return uv


def epipolar_far(a: View, b: View, radius: float, samples: int = 64) -> np.ndarray:
    """(N_a,) bool: no keypoint of ``b`` lies within ``radius`` px of the keypoint's epipolar
    segment in b (its ray between a's depth bounds, sampled uniformly in inverse depth; the
    radius grows by half the largest sample spacing)."""
    n = len(a.kpts)
    if n == 0:
        return np.zeros(0, bool)
    if len(b.kpts) == 0:
        return np.ones(n, bool)
    xn = normalized(a.camera, a.kpts)
    z = 1.0 / np.linspace(1.0 / a.bounds[0], 1.0 / a.bounds[1], samples)
    Xc = np.c_[xn, np.ones(n)][:, None, :] * z[None, :, None]  # (N, S, 3) in a's frame
    Xw = (Xc - a.t) @ a.R  # R^T (x - t)
    uv = _project_guarded(b, Xw.reshape(-1, 3)).reshape(n, samples, 2)
    inside = _inside(uv.reshape(-1, 2), b.size).reshape(n, samples)
    step = np.linalg.norm(np.diff(uv, axis=1), axis=-1)
    step = np.where(inside[:, 1:] & inside[:, :-1], step, 0.0)
    reach = radius + 0.5 * np.nan_to_num(step, nan=0.0).max(1)
    dist = np.full((n, samples), np.inf)
    if inside.any():
        dist[inside] = cKDTree(b.kpts).query(uv[inside])[0]
    return ~(dist <= reach[:, None]).any(1)


def _verdicts(a: View, b: View, match_px: float, unmatched_px: float, occlusion=None):
    """Per keypoint of a (N_a,): the keypoint of b it lands on (lifted at its point's depth),
    UNMATCHED or UNKNOWN. ``occlusion``: (ratio, radius px) of :func:`occluded`, or None."""
    out = np.full(len(a.kpts), UNKNOWN, np.int64)
    has = np.flatnonzero(a.point >= 0)
    if len(has) == 0:
        return out
    p = a.point[has]
    uv = _project_guarded(b, a.lifted[has])
    inside = _inside(uv, b.size)
    observed = b.observes[p]
    out[has[~inside]] = UNMATCHED  # out of b's view (or behind it)
    look = observed & inside
    if look.any() and len(b.kpts):
        d, nn = cKDTree(b.kpts).query(uv[look])
        rows = has[look]
        out[rows[d < match_px]] = nn[d < match_px]
        out[rows[d > unmatched_px]] = UNMATCHED
    elif look.any():
        out[has[look]] = UNMATCHED
    hidden = inside & ~observed
    if occlusion is not None and hidden.any():
        ratio, radius = occlusion
        z = (a.lifted[has[hidden]] @ b.R.T + b.t)[:, 2]
        out[has[hidden][occluded(b, uv[hidden], z, radius, ratio)]] = UNMATCHED
    return out


def transfer_stretch(
    src: np.ndarray, dst: np.ndarray, query: np.ndarray, k: int = 8, radius: float = 30.0
) -> np.ndarray:
    """(Q,) anisotropy of the local image-to-image transfer at each query pixel (Q, 2): the
    ratio of the singular values of the affine map fitted (least squares) to the ``k``
    nearest points within ``radius`` px, positions src (P, 2) in this view and dst (P, 2) in
    the other; inf with fewer than 4 such points or a degenerate fit. Large on grazing
    surfaces and across depth edges, where a pixel of detection error becomes several in
    the other view."""
    out = np.full(len(query), np.inf)
    if len(src) < 4 or len(query) == 0:
        return out
    d, nn = cKDTree(src).query(query, k=min(k, len(src)), distance_upper_bound=radius)
    valid = np.isfinite(d)
    enough = valid.sum(1) >= 4
    if not enough.any():
        return out
    nn, w = np.where(valid, nn, 0)[enough], valid[enough].astype(np.float64)[..., None]
    x, y = src[nn], dst[nn]  # (Q, k, 2)
    cx = (w * x).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    cy = (w * y).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    x, y = (x - cx) * w, (y - cy) * w
    xtx = np.einsum("qki,qkj->qij", x, x) + 1e-9 * np.eye(2)
    A = np.linalg.solve(xtx, np.einsum("qki,qkj->qij", x, y))
    sv = np.linalg.svd(A, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = sv[:, 0] / sv[:, 1]
    out[np.flatnonzero(enough)] = np.where(np.isfinite(ratio), ratio, np.inf)
    return out


def sparse_labels(
    a: View,
    b: View,
    match_px: float = 3.0,
    unmatched_px: float = 5.0,
    samples: int = 64,
    epipolar: bool = True,
    max_stretch: float = 2.0,
    occlusion_ratio: float | None = None,
    occlusion_px: float = 8.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels of views a and b (:func:`scene_views`), as the module docstring says: matches
    (K, 2), unmatched_a (U,), unmatched_b (V,) (the shape of
    ``synthetic.geometry.true_matches``)."""
    occlusion = None if occlusion_ratio is None else (occlusion_ratio, occlusion_px)
    va = _verdicts(a, b, match_px, unmatched_px, occlusion)
    vb = _verdicts(b, a, match_px, unmatched_px, occlusion)
    # candidate pairs from either side; the other side must not contradict
    cand = {(int(i), int(j)) for i, j in zip(np.flatnonzero(va >= 0), va[va >= 0], strict=True)}
    cand |= {(int(i), int(j)) for j, i in zip(np.flatnonzero(vb >= 0), vb[vb >= 0], strict=True)}
    cand = [(i, j) for i, j in cand if va[i] in (j, UNKNOWN) and vb[j] in (i, UNKNOWN)]
    use_a = np.bincount([i for i, _ in cand], minlength=len(a.kpts))
    use_b = np.bincount([j for _, j in cand], minlength=len(b.kpts))
    matches = np.array(
        sorted((i, j) for i, j in cand if use_a[i] == 1 and use_b[j] == 1), np.int64
    ).reshape(-1, 2)
    if max_stretch and len(matches):
        # the transfer at the match from the points both views observe
        common = np.flatnonzero(a.observes & b.observes)
        ua, ub = _project_guarded(a, a.X[common]), _project_guarded(b, a.X[common])
        ok = np.isfinite(ua).all(1) & np.isfinite(ub).all(1)
        stretch = transfer_stretch(ua[ok], ub[ok], a.kpts[matches[:, 0]])
        matches = matches[stretch <= max_stretch]
    # a keypoint claimed by the other side is not unmatched
    claimed_a = np.zeros(len(a.kpts), bool)
    claimed_a[vb[vb >= 0]] = True
    claimed_b = np.zeros(len(b.kpts), bool)
    claimed_b[va[va >= 0]] = True
    un_a, un_b = (va == UNMATCHED) & ~claimed_a, (vb == UNMATCHED) & ~claimed_b
    if epipolar:
        un_a |= epipolar_far(a, b, unmatched_px, samples) & (va == UNKNOWN) & ~claimed_a
        un_b |= epipolar_far(b, a, unmatched_px, samples) & (vb == UNKNOWN) & ~claimed_b
    un_a[matches[:, 0]] = False
    un_b[matches[:, 1]] = False
    return matches, np.flatnonzero(un_a), np.flatnonzero(un_b)


def scene_views(ref: dict, kpts: list[np.ndarray], depth_px: float, margin: float) -> list[View]:
    """Views of the reference's images with the keypoints ``kpts`` (one array per image)."""
    X = ref["points3D"]
    ids = point_ids_per_image(ref)
    views = []
    for i, (camera, k) in enumerate(zip(ref["cameras"], kpts, strict=True)):
        R, t = ref["R"][i], ref["t"][i]
        uv, z = project(camera, R, t, X[ids[i]])
        observes = np.zeros(len(X), bool)
        observes[ids[i]] = True
        point = keypoint_points(np.asarray(k, np.float64), uv, ids[i], depth_px)
        if len(z):
            lo, hi = np.percentile(z[z > 0], [1, 99])
            bounds = (lo / margin, hi * margin)
        else:
            bounds = (1e-3, 1e3)
        views.append(View(k, camera, R, t, point, observes, bounds, X))
    return views


# the features the reference geometry of a scene with gt/ is triangulated from
REFERENCE_FEATURES = {
    "sift": {"type": "sift", "max_keypoints": 8192, "resize_max": None},
    "disk": {"type": "disk", "max_keypoints": 2048, "resize_max": None},
}


def build_reference(scene: str, rconf: dict) -> Path:
    """``reference.h5`` of a scene (``data.real`` settings ``rconf``), built when missing:
    from the gt cameras and :data:`REFERENCE_FEATURES`, or COLMAP's reconstruction with the
    points of the kinds its ``colmap.<scene>.triangulate`` names added."""
    src, out = Path(rconf["datasets"]) / scene, Path(rconf["cache"]) / scene
    if (out / REFERENCE).is_file() and (src / "gt").is_dir():
        return out / REFERENCE
    if not (src / "images").is_dir():
        raise GroupmatchError(f"{src / 'images'} does not exist: check data.real.datasets")
    out.mkdir(parents=True, exist_ok=True)
    refconf = {**default_reference, **(rconf.get("reference") or {})}
    if not (src / "gt").is_dir():
        cconf = {**default_colmap, **((rconf.get("colmap") or {}).get(scene) or {})}
        path = colmap_reference(src, out, cconf)
        for kind in cconf["triangulate"]:
            extract(src / "images", out / f"{kind}.h5", REFERENCE_FEATURES[kind], progress=False)
        if add_triangulated(path, out, cconf["triangulate"], refconf):
            # labels from the reference without those points are out of date
            (out / CACHE).unlink(missing_ok=True)
            (out / PARTIAL).unlink(missing_ok=True)
        return path
    for kind in refconf["features"]:
        extract(src / "images", out / f"{kind}.h5", REFERENCE_FEATURES[kind], progress=False)
    return gt_reference(src, out, refconf)


def real_conf(dconf: dict) -> dict:
    """``data.real`` of the data config ``dconf`` over :data:`default_real`."""
    return {**default_real, **(dconf.get("real") or {})}


def build_scene(scene: str, conf: dict, seed: int, progress: bool = True) -> Path:
    """Features, reference geometry and label cache of one real scene (each skipped when done).
    Returns the cache path."""
    rconf = real_conf(conf)
    src = Path(rconf["datasets"]) / scene
    out = Path(rconf["cache"]) / scene
    cache = out / CACHE
    reference = build_reference(scene, rconf)  # first: it drops labels it makes out of date
    epipolar = scene not in rconf["no_epipolar_scenes"]
    settings = {k: rconf[k] for k in LABEL_SETTINGS} | {"epipolar": epipolar}
    cache_settings = settings | {k: rconf[k] for k in GROUP_SETTINGS}
    cache_settings |= {"num_sources": list(conf["num_sources"]), "overlap": list(conf["overlap"])}
    cache_settings["seed"] = seed
    if cache.is_file():
        stored = torch.load(cache, weights_only=True).get("settings")
        # caches written before they kept their settings: those of version 3's labels
        unchanged = rconf["occlusion_ratio"] is None and not rconf["lookalikes"]
        if stored == cache_settings or (stored is None and unchanged):
            return cache
        logger.info("%s was labelled with other settings: labelling %s again", cache, scene)
    ref = read_reference(reference)
    fconf = dict(rconf["features"])
    kind = fconf["type"]
    extract(src / "images", out / f"{kind}.h5", fconf, progress=progress)
    have = set(list_feature_names(out / f"{kind}.h5"))
    keep = [i for i, n in enumerate(ref["names"]) if n in have and ref["registered"][i]]
    feats = [read_features(out / f"{kind}.h5", ref["names"][i]) for i in keep]
    sub = {**ref, "names": [ref["names"][i] for i in keep]}
    sub["cameras"] = [ref["cameras"][i] for i in keep]
    sub["R"], sub["t"] = ref["R"][keep], ref["t"][keep]
    remap = np.full(len(ref["names"]), -1)
    remap[keep] = np.arange(len(keep))
    obs = remap[ref["obs_image"]] >= 0
    sub["obs_image"], sub["obs_point"] = remap[ref["obs_image"][obs]], ref["obs_point"][obs]
    views = scene_views(
        sub, [f["keypoints"] for f in feats], rconf["depth_px"], rconf["depth_margin"]
    )

    @functools.cache
    def labels(i, j):
        return sparse_labels(
            views[i], views[j], rconf["match_px"], rconf["unmatched_px"],
            rconf["segment_samples"], epipolar, rconf["max_stretch"],
            rconf["occlusion_ratio"], rconf["occlusion_px"],
        )  # fmt: skip

    overlap = reference_covisibility(sub)
    rng = np.random.default_rng(seed)
    groups = pick_groups(
        overlap,
        rng,
        tuple(conf["num_sources"]),
        tuple(conf["overlap"]),
        rconf["groups_per_target"],
    )
    groups = cap_groups(groups, rconf["max_groups"], rng)
    if rconf["lookalikes"]:
        groups += lookalike_groups(
            overlap, pipeline_pairs(out / f"{kind}.h5", sub["names"], out / "overlap"), rng,
            tuple(conf["num_sources"]), tuple(conf["overlap"]), rconf["lookalikes"],
            rconf["lookalike_max_covisibility"],
        )  # fmt: skip
    source_tracks = inference_tracks(feats, sub["cameras"])

    def label(t, sources, lookalike=None):
        record = label_group(feats, t, sources, labels, source_tracks)
        return record | {"lookalike": lookalike or [False] * len(sources)}

    out_groups = label_groups(
        groups,
        label,
        out / PARTIAL,
        settings,
        progress=f"[real {scene}]" if progress else None,
    )
    data = {
        "kind": "real",
        "scene": scene,
        "names": sub["names"],
        "cameras": [camera_record(c) for c in sub["cameras"]],
        "R": torch.from_numpy(np.asarray(sub["R"])),
        "t": torch.from_numpy(np.asarray(sub["t"])),
        "features": [feature_record(f) for f in feats],
        "groups": out_groups,
        "settings": cache_settings,
    }
    save_atomic(data, cache)
    (out / PARTIAL).unlink(missing_ok=True)
    return cache


def pipeline_pairs(features: Path, names: list[str], out_dir: Path) -> np.ndarray:
    """(N, N) bool: the pairs of ``names`` that the pipeline's overlap stage (its defaults)
    would match on these features; its outputs are kept in ``out_dir``."""
    paths = retrieval.run(features, out_dir, names=names)
    index = {n: i for i, n in enumerate(names)}
    matched = np.zeros((len(names), len(names)), bool)
    for a, b in read_pairs(paths["pairs"]):
        matched[index[a], index[b]] = matched[index[b], index[a]] = True
    return matched


def label_groups(
    groups: list, label, partial: Path, settings: dict, every: int = 10, progress: str | None = None
) -> list[dict]:
    """``label(*group)`` of each group ((target, sources, ...)), in order. Every ``every``
    groups the records so far are kept in ``partial``; a run that finds it, written for the
    same groups and label ``settings``, goes on after them (a label cache of a large scene
    takes most of an hour, and background runs die when a session ends). The caller removes
    ``partial`` once the records are saved."""
    key = [[int(t), [int(x) for x in s], *rest] for t, s, *rest in groups]
    key = {"groups": key, "settings": settings}
    done = []
    if partial.is_file():
        saved = torch.load(partial, weights_only=True)
        if saved.get("key") == key:
            done = saved["records"]
    for k in range(len(done), len(groups)):
        done.append(label(*groups[k]))
        if (k + 1) % every == 0 and k + 1 < len(groups):
            save_atomic({"key": key, "records": done}, partial)
            if progress:
                print(f"{progress} {k + 1}/{len(groups)} groups", flush=True)
    return done


def cap_groups(groups: list, max_groups: int | None, rng: np.random.Generator) -> list:
    """``groups`` unchanged when within ``max_groups`` (or no cap), else that many drawn without
    replacement, in their original order."""
    if max_groups is None or len(groups) <= max_groups:
        return groups
    keep = np.sort(rng.choice(len(groups), int(max_groups), replace=False))
    return [groups[k] for k in keep]


def scene_seed(rconf: dict, scene: str) -> int:
    """The group-drawing seed of a scene: stable whatever the split lists hold."""
    return int(rconf["seed"]) + zlib.crc32(scene.encode()) % 100000


def check_scenes(rconf: dict) -> None:
    """Refuse, before any scene is built, a split naming a scene that ``data.real.datasets``
    lacks: a misspelt last scene would otherwise be found hours into the caches."""
    root = Path(rconf["datasets"])
    if not root.is_dir():
        raise GroupmatchError(
            f"data.real.datasets: {root} is not a folder: give the folder of the real photo sets"
        )
    there = sorted(p.name for p in root.iterdir() if (p / "images").is_dir())
    for split in ("train", "val"):
        missing = [s for s in rconf[f"{split}_scenes"] if s not in there]
        if missing:
            raise GroupmatchError(
                f"data.real.{split}_scenes: {root} has no scene {', '.join(missing)} (a folder "
                f"with images/; it has {', '.join(there) or 'none'})"
            )


def build_split(conf: dict, split: str, progress: bool = True) -> list[Path]:
    """Build (or reuse) the label caches of the real scenes of ``split`` (``data.real.
    {split}_scenes``); returns their paths."""
    rconf = real_conf(conf)
    scenes = list(rconf[f"{split}_scenes"])
    if not scenes:
        raise GroupmatchError(f"data.real.{split}_scenes is empty: name the scenes of the split")
    overlap = set(rconf["train_scenes"]) & set(rconf["val_scenes"])
    if overlap:
        raise GroupmatchError(f"data.real: scenes in both splits: {', '.join(sorted(overlap))}")
    check_scenes(rconf)
    out = []
    for k, scene in enumerate(scenes):
        out.append(build_scene(scene, conf, scene_seed(rconf, scene), progress))
        if progress:
            print(f"[real {split}] {k + 1}/{len(scenes)} {scene} done", flush=True)
    return out


__all__ = [
    "REFERENCE_FEATURES",
    "View",
    "build_reference",
    "build_scene",
    "build_split",
    "cap_groups",
    "epipolar_far",
    "keypoint_points",
    "label_groups",
    "occluded",
    "pipeline_pairs",
    "scene_seed",
    "scene_views",
    "sparse_labels",
]
