"""Pictures of a run, drawn with OpenCV: the matches of a pair, the groups and the co-visibility
graph, and the track lengths of an image's keypoints.

Every figure is an RGB uint8 (H, W, 3) array; :func:`write_picture` saves one. Keypoints are in
COLMAP's convention (centre of the top-left pixel at (0.5, 0.5)), drawn at subpixel precision.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .errors import GroupmatchError
from .export import image_dir_of, load_model
from .grouping import build_graph, read_groups, read_names, summarize_groups, validate_overlap
from .images import read_image
from .io import atomic_write, list_feature_names, read_features, read_matches
from .text import plural
from .tracks import list_track_groups, read_tracks

FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 4  # subpixel bits of cv2's drawing functions
WHITE, BLACK, GREY = (255, 255, 255), (0, 0, 0), (150, 150, 150)
OUTLIER = (230, 40, 40)
BAR = 34  # height of title and legend bars


def colormap(values: np.ndarray, name: int = cv2.COLORMAP_VIRIDIS) -> np.ndarray:
    """(K,) values in [0, 1] -> (K, 3) uint8 RGB colours."""
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0, 1)
    lut = np.round(v * 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(lut, name).reshape(-1, 3)[:, ::-1].copy()


def group_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB, well-separated hues (golden-ratio steps)."""
    hues = (np.arange(n) * 0.618034) % 1.0
    rgb = [colorsys.hsv_to_rgb(h, 0.75, 0.95) for h in hues]
    return np.round(np.array(rgb).reshape(-1, 3) * 255).astype(np.uint8)


def _pt(xy) -> tuple[int, int]:
    """Subpixel cv2 point from COLMAP pixel coordinates."""
    return tuple(int(round((float(v) - 0.5) * (1 << SHIFT))) for v in xy)


def _color(c) -> tuple[int, int, int]:
    return tuple(int(v) for v in c)


def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale=0.5, color=BLACK) -> None:
    cv2.putText(img, text, org, FONT, scale, color, 1, cv2.LINE_AA)


def bar(width: int, height: int = BAR, color=WHITE) -> np.ndarray:
    return np.full((height, width, 3), color, np.uint8)


def colorbar(width: int, name: int, left: str, right: str, label: str) -> tuple[np.ndarray, int]:
    """A legend bar: ``label``, then a gradient from ``left`` to ``right``; and its right end."""
    out = bar(width)
    put_text(out, label, (8, 22))
    x = 16 + cv2.getTextSize(label, FONT, 0.5, 1)[0][0]
    put_text(out, left, (x, 22), 0.45)
    x += cv2.getTextSize(left, FONT, 0.45, 1)[0][0] + 6
    w = min(200, max(20, width - x - 60))
    out[10:24, x : x + w] = colormap(np.linspace(0, 1, w), name)[None]
    put_text(out, right, (x + w + 6, 22), 0.45)
    return out, x + w + 12 + cv2.getTextSize(right, FONT, 0.45, 1)[0][0]


def title_bar(width: int, lines: Sequence[str]) -> np.ndarray:
    out = bar(width, 10 + 20 * len(lines))
    for k, line in enumerate(lines):
        put_text(out, line, (8, 24 + 20 * k))
    return out


# the picture formats -o may name, by suffix, with OpenCV's encoder settings for each
PICTURE_FORMATS = {
    ".png": [cv2.IMWRITE_PNG_COMPRESSION, 9],
    ".jpg": [cv2.IMWRITE_JPEG_QUALITY, 95],
    ".jpeg": [cv2.IMWRITE_JPEG_QUALITY, 95],
    ".webp": [cv2.IMWRITE_WEBP_QUALITY, 95],
    ".tif": [],
    ".tiff": [],
    ".bmp": [],
}


def check_picture_path(path: Path | str, what: str = "-o") -> Path:
    """Refuse a picture path whose suffix names no format :func:`write_picture` writes (a PNG
    named ``g.pdf`` opens nowhere)."""
    path = Path(path)
    if path.suffix.lower() not in PICTURE_FORMATS:
        given = f"a {path.suffix} picture" if path.suffix else "a picture without a suffix"
        raise GroupmatchError(
            f"{what} {path}: cannot write {given}: end the name in .png or .jpg "
            "(also .webp, .tif, .bmp)"
        )
    return path


def write_picture(path: Path | str, image: np.ndarray) -> Path:
    """Save an RGB figure (atomically) in the format its suffix names (PNG, JPEG, ...)."""
    path = check_picture_path(path, "picture")
    suffix = path.suffix.lower()
    ok, data = cv2.imencode(suffix, np.ascontiguousarray(image[..., ::-1]), PICTURE_FORMATS[suffix])
    if not ok:
        raise GroupmatchError(f"cannot encode the picture for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, data.tobytes())


def _fit(image: np.ndarray, height: int) -> tuple[np.ndarray, float]:
    scale = height / image.shape[0]
    if scale == 1:
        return image, 1.0
    size = (max(1, round(image.shape[1] * scale)), height)
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), scale


def _features(out_dir: Path, name: str) -> dict[str, np.ndarray]:
    path = out_dir / "features.h5"
    if not path.is_file():
        raise GroupmatchError(f"{path} does not exist: run 'groupmatch reconstruct' into {out_dir}")
    if name not in list_feature_names(path):
        raise GroupmatchError(f"image {name!r} is not in {path}: use a name from images.txt")
    return read_features(path, name)


# --- matches ---------------------------------------------------------------------------------


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: np.ndarray,
    scores: np.ndarray,
    inliers: np.ndarray,
    title: Sequence[str] = (),
    max_width: int = 1600,
    gap: int = 10,
) -> np.ndarray:
    """Two images side by side with their (K, 2) matches: inliers coloured by score (viridis,
    from the lowest to the highest score), outliers as thin red lines under them."""
    h = min(image0.shape[0], image1.shape[0])
    width = image0.shape[1] * h / image0.shape[0] + image1.shape[1] * h / image1.shape[0]
    if width + gap > max_width:
        h = max(16, int(h * (max_width - gap) / width))
    im0, s0 = _fit(image0, h)
    im1, s1 = _fit(image1, h)
    canvas = np.full((h, im0.shape[1] + gap + im1.shape[1], 3), 255, np.uint8)
    canvas[:, : im0.shape[1]] = im0
    canvas[:, im0.shape[1] + gap :] = im1
    off = im0.shape[1] + gap
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    p0 = np.asarray(kpts0, np.float64)[matches[:, 0]] * s0
    p1 = np.asarray(kpts1, np.float64)[matches[:, 1]] * s1 + [off, 0]
    scores = np.asarray(scores, np.float64)
    lo, hi = (float(scores.min()), float(scores.max())) if len(scores) else (0.0, 1.0)
    colors = colormap((scores - lo) / (hi - lo) if hi > lo else np.ones_like(scores))
    for k in np.flatnonzero(~inliers):
        cv2.line(canvas, _pt(p0[k]), _pt(p1[k]), OUTLIER, 1, cv2.LINE_AA, SHIFT)
    for k in np.flatnonzero(inliers)[np.argsort(scores[inliers], kind="stable")]:
        c = _color(colors[k])
        cv2.line(canvas, _pt(p0[k]), _pt(p1[k]), c, 1, cv2.LINE_AA, SHIFT)
        cv2.circle(canvas, _pt(p0[k]), 2 << SHIFT, c, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(canvas, _pt(p1[k]), 2 << SHIFT, c, -1, cv2.LINE_AA, SHIFT)
    w = canvas.shape[1]
    legend, lx = colorbar(w, cv2.COLORMAP_VIRIDIS, f"{lo:.2f}", f"{hi:.2f}", "inlier score")
    lx = min(w - 90, lx + 10)
    cv2.line(legend, (lx, 17), (lx + 24, 17), OUTLIER, 2, cv2.LINE_AA)
    put_text(legend, "outlier", (lx + 30, 22), 0.45)
    return np.vstack([title_bar(w, title), canvas, legend])


def fundamental_inliers(
    kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, max_error: float = 4.0, seed=0
) -> np.ndarray:
    """(K,) bool inliers of a fresh, seeded RANSAC fundamental matrix (all False under 8)."""
    if len(matches) < 8:
        return np.zeros(len(matches), bool)
    cv2.setRNGSeed(int(seed))
    p0 = np.asarray(kpts0, np.float64)[matches[:, 0]]
    p1 = np.asarray(kpts1, np.float64)[matches[:, 1]]
    _, mask = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, max_error, 0.9999, 10000)
    return np.zeros(len(matches), bool) if mask is None else mask.ravel().astype(bool)


def database_inliers(
    database: Path, name0: str, name1: str, matches: np.ndarray
) -> np.ndarray | None:
    """(K,) bool: which matches are inliers of the pair's two-view geometry in the COLMAP
    database; None when the database does not hold the pair."""
    if not database.is_file():
        return None
    with pycolmap.Database.open(database) as db:
        im0, im1 = db.read_image_with_name(name0), db.read_image_with_name(name1)
        if (
            im0 is None
            or im1 is None
            or not db.exists_two_view_geometry(im0.image_id, im1.image_id)
        ):
            return None
        inl = np.asarray(db.read_two_view_geometry(im0.image_id, im1.image_id).inlier_matches)
    inl = inl.reshape(-1, 2).astype(np.int64)
    key = lambda m: m[:, 0] * (1 << 32) + m[:, 1]  # noqa: E731
    return np.isin(key(np.asarray(matches, np.int64).reshape(-1, 2)), key(inl))


def pair_inliers(
    out_dir: Path, name0: str, name1: str, kpts0, kpts1, matches, seed: int = 0
) -> tuple[np.ndarray, str]:
    """Inliers from OUT/database.db, else a fresh F-RANSAC; and which of the two it was."""
    inliers = database_inliers(out_dir / "database.db", name0, name1, matches)
    if inliers is not None:
        return inliers, "two-view geometry of database.db"
    return fundamental_inliers(kpts0, kpts1, matches, seed=seed), f"F-RANSAC, seed {seed}"


def matches_figure(
    out_dir: Path | str,
    name0: str,
    name1: str,
    image_dir: Path | str | None = None,
    seed: int = 0,
    max_width: int = 1600,
    gray: bool = True,
) -> tuple[np.ndarray, dict]:
    """The match picture of a pair of a run and its numbers (matches, inliers, source); the
    photos are drawn in grey (``gray``) so the coloured lines stand out."""
    out_dir = Path(out_dir)
    f0, f1 = _features(out_dir, name0), _features(out_dir, name1)
    path = out_dir / "matches.h5"
    try:
        matches, scores = read_matches(path, name0, name1)
    except (KeyError, OSError):
        raise GroupmatchError(
            f"pair {name0} {name1} is not in {path}: choose a pair from {out_dir / 'pairs.txt'}"
        ) from None
    inliers, source = pair_inliers(
        out_dir, name0, name1, f0["keypoints"], f1["keypoints"], matches, seed
    )
    images = image_dir_of(out_dir, image_dir)
    n, k = len(matches), int(inliers.sum())
    title = [
        f"{name0} - {name1}: {plural(n, 'match', 'matches')}, {plural(k, 'inlier')} "
        f"({100 * k / max(n, 1):.1f}%)",
        f"inliers: {source}",
    ]
    pics = [read_image(images / n, grayscale=gray) for n in (name0, name1)]
    if gray:
        # faded towards white: the lines stand out and the picture compresses better
        pics = [cv2.cvtColor(p // 2 + 100, cv2.COLOR_GRAY2RGB) for p in pics]
    fig = draw_matches(
        *pics,
        f0["keypoints"],
        f1["keypoints"],
        matches,
        scores,
        inliers,
        title,
        max_width,
    )
    return fig, {"matches": n, "inliers": k, "source": source}


# --- groups ----------------------------------------------------------------------------------


def group_order(n: int, groups: Sequence[Sequence[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Image order with every group contiguous (ungrouped images last) and each image's group
    (-1 for none)."""
    label = np.full(n, -1, np.int64)
    for g, members in enumerate(groups):
        label[list(members)] = g
    order = [i for members in groups for i in members] + [i for i in range(n) if label[i] < 0]
    return np.array(order, np.int64), label


def draw_heatmap(
    overlap: np.ndarray, groups: Sequence[Sequence[int]], size: int = 560
) -> np.ndarray:
    """The (N, N) overlap with rows and columns in group order, every group's block outlined in
    its colour and a strip of group colours along the top and left."""
    n = len(overlap)
    order, label = group_order(n, groups)
    cell = max(1, size // n)
    side, strip = cell * n, 8
    values = np.asarray(overlap, np.float64)[np.ix_(order, order)]
    heat = colormap(values.ravel(), cv2.COLORMAP_MAGMA).reshape(n, n, 3)
    heat = cv2.resize(heat, (side, side), interpolation=cv2.INTER_NEAREST)
    colors = group_colors(len(groups))
    out = np.full((side + strip + 2, side + strip + 2, 3), 255, np.uint8)
    out[strip + 2 :, strip + 2 :] = heat
    start = 0
    for g, members in enumerate(groups):
        a, b = start * cell, (start + len(members)) * cell
        c = _color(colors[g])
        out[:strip, strip + 2 + a : strip + 2 + b] = c
        out[strip + 2 + a : strip + 2 + b, :strip] = c
        o = strip + 2
        cv2.rectangle(out, (o + a, o + a), (o + b - 1, o + b - 1), c, 2 if cell > 3 else 1)
        start += len(members)
    return out


def circle_layout(n: int, order: np.ndarray, size: int, margin: int = 30) -> np.ndarray:
    """(N, 2) node positions on a circle, in ``order`` (so each group is one arc)."""
    angles = 2 * np.pi * np.arange(n) / max(n, 1) - np.pi / 2
    r = size / 2 - margin
    pos = np.empty((n, 2))
    pos[order] = np.stack([np.cos(angles), np.sin(angles)], -1) * r + size / 2
    return pos


def draw_graph(
    overlap: np.ndarray, groups: Sequence[Sequence[int]], min_overlap: float, size: int = 560
) -> np.ndarray:
    """The co-visibility graph (edges where the symmetric overlap exceeds ``min_overlap``, darker
    for more overlap, intra-group edges in the group's colour) with nodes coloured by group."""
    n = len(overlap)
    order, label = group_order(n, groups)
    pos = circle_layout(n, order, size) + 0.5
    colors = group_colors(len(groups))
    out = np.full((size, size, 3), 255, np.uint8)
    graph = build_graph(overlap, min_overlap)
    edges = sorted(graph.edges(data="weight"), key=lambda e: e[2])
    for i, j, w in edges:
        if label[i] >= 0 and label[i] == label[j]:
            continue
        gray = int(220 - 160 * w)
        cv2.line(out, _pt(pos[i]), _pt(pos[j]), (gray,) * 3, 1, cv2.LINE_AA, SHIFT)
    for i, j, _ in edges:
        if label[i] >= 0 and label[i] == label[j]:
            cv2.line(out, _pt(pos[i]), _pt(pos[j]), _color(colors[label[i]]), 3, cv2.LINE_AA, SHIFT)
    radius = int(np.clip(0.35 * np.pi * (size / 2 - 30) / max(n, 1), 4, 12))
    for i in range(n):
        c = _color(colors[label[i]]) if label[i] >= 0 else GREY
        cv2.circle(out, _pt(pos[i]), radius << SHIFT, c, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(out, _pt(pos[i]), radius << SHIFT, BLACK, 1, cv2.LINE_AA, SHIFT)
        if radius >= 7:
            text = str(i)
            (tw, th), _ = cv2.getTextSize(text, FONT, 0.35, 1)
            x, y = pos[i]
            put_text(out, text, (int(x - tw / 2), int(y + th / 2)), 0.35)
    return out


def load_groups(out_dir: Path) -> tuple[np.ndarray, list[str], list[list[int]], dict]:
    """overlap.npy, images.txt and groups.json of a run as (overlap (N, N), names, groups as
    row indices, grouping parameters); no groups.json gives no groups."""
    overlap_path, names_path = out_dir / "overlap.npy", out_dir / "images.txt"
    for path in (overlap_path, names_path):
        if not path.is_file():
            raise GroupmatchError(f"{path} does not exist: run 'groupmatch reconstruct' first")
    names = read_names(names_path)
    overlap = np.load(overlap_path, allow_pickle=False)
    validate_overlap(overlap, names, str(overlap_path), symmetrize="max")
    groups_path = out_dir / "groups.json"
    if not groups_path.is_file():
        return overlap, names, [], {}
    named, params = read_groups(groups_path)
    index = {n: i for i, n in enumerate(names)}
    unknown = [n for g in named for n in g if n not in index]
    if unknown:
        raise GroupmatchError(f"{groups_path}: image {unknown[0]!r} is not in {names_path}")
    return overlap, names, [[index[n] for n in g] for g in named], params


def groups_figure(out_dir: Path | str, size: int = 560) -> tuple[np.ndarray, dict]:
    """The overlap heat map (group order) beside the co-visibility graph, and its numbers."""
    out_dir = Path(out_dir)
    overlap, names, groups, params = load_groups(out_dir)
    min_overlap = float(params.get("min_overlap", 0.1))
    sym = validate_overlap(overlap, names, symmetrize="mean")
    heat = draw_heatmap(overlap, groups, size)
    graph = draw_graph(sym, groups, min_overlap, heat.shape[0])
    gap = np.full((heat.shape[0], 20, 3), 255, np.uint8)
    body = np.hstack([heat, gap, graph])
    w = body.shape[1]
    n_edges = build_graph(sym, min_overlap).number_of_edges()
    summary = summarize_groups([[names[i] for i in g] for g in groups]) if groups else "no groups"
    title = [
        f"{plural(len(names), 'image')}: {summary}",
        f"left: overlap O[i, j] in group order; right: {plural(n_edges, 'pair')} with overlap > "
        f"{min_overlap:g}, node = image index",
    ]
    legend, _ = colorbar(w, cv2.COLORMAP_MAGMA, "0", "1", "overlap")
    fig = np.vstack([title_bar(w, title), body, legend])
    return fig, {"images": len(names), "groups": len(groups), "edges": n_edges}


# --- tracks ----------------------------------------------------------------------------------


def model_track_lengths(rec: pycolmap.Reconstruction, name: str, num_keypoints: int) -> np.ndarray:
    """(N,) int64: for each keypoint of ``name``, the number of images observing its 3D point
    (0 for none)."""
    image = rec.find_image_with_name(name)
    if image is None or not image.has_pose:
        raise GroupmatchError(f"{name} is not registered in the model: try --source group")
    points = image.points2D
    if len(points) != num_keypoints:
        raise GroupmatchError(
            f"{name} has {len(points)} keypoints in the model but {num_keypoints} in features.h5"
        )
    out = np.zeros(num_keypoints, np.int64)
    for k, p in enumerate(points):
        if p.has_point3D():
            out[k] = rec.points3D[p.point3D_id].track.length()
    return out


def group_track_lengths(tracks_path: Path, name: str) -> np.ndarray:
    """(N,) int64: for each keypoint of ``name``, the number of images of its intra-group track
    (0 for none)."""
    for key in list_track_groups(tracks_path):
        members, ids = read_tracks(tracks_path, key)
        if name in members:
            ids_all = np.concatenate([t[t >= 0] for t in ids] + [np.zeros(0, np.int64)])
            counts = np.bincount(ids_all, minlength=1)
            t = ids[members.index(name)]
            return np.where(t >= 0, counts[np.maximum(t, 0)], 0)
    raise GroupmatchError(f"{name} is in no group of {tracks_path}")


def draw_histogram(lengths: np.ndarray, height: int, width: int = 260) -> np.ndarray:
    """Bars: number of keypoints per track length >= 2, coloured like the keypoints."""
    out = np.full((height, width, 3), 255, np.uint8)
    tracked = lengths[lengths >= 2]
    put_text(out, "keypoints per track length", (10, 22), 0.45)
    if not len(tracked):
        put_text(out, "none in a track", (10, 50), 0.45)
        return out
    top = int(tracked.max())
    counts = np.bincount(tracked, minlength=top + 1)[2:]
    colors = colormap(np.linspace(0, 1, len(counts)) if len(counts) > 1 else [1.0])
    x0, y0, y1 = 40, 40, min(height - 30, 260)
    bw = max(2, (width - x0 - 10) // len(counts))
    for k, c in enumerate(counts):
        h = int(round((y1 - y0) * c / counts.max()))
        cv2.rectangle(
            out, (x0 + k * bw, y1 - h), (x0 + (k + 1) * bw - 2, y1), _color(colors[k]), -1
        )
        if len(counts) <= 12 or k % 2 == 0:
            put_text(out, str(k + 2), (x0 + k * bw, y1 + 16), 0.35)
    put_text(out, str(int(counts.max())), (4, y0 + 8), 0.35)
    put_text(out, "0", (24, y1), 0.35)
    return out


def draw_curves(
    series: dict[str, tuple[Sequence[float], Sequence[float]]],
    title: str,
    width: int = 420,
    height: int = 260,
) -> np.ndarray:
    """Line chart of named (x, y) series on shared axes, with a legend and the axis ranges."""
    out = np.full((height, width, 3), 255, np.uint8)
    put_text(out, title, (10, 20), 0.45)
    x0, y0, x1, y1 = 50, 34, width - 12, height - 40
    cv2.rectangle(out, (x0, y0), (x1, y1), GREY, 1)
    pts = [(np.asarray(x, float), np.asarray(y, float)) for x, y in series.values()]
    pts = [(x[np.isfinite(y)], y[np.isfinite(y)]) for x, y in pts]
    if not any(len(x) for x, _ in pts):
        put_text(out, "no data yet", (x0 + 10, y0 + 30), 0.4)
        return out
    xs = np.concatenate([x for x, _ in pts])
    ys = np.concatenate([y for _, y in pts])
    lo_x, hi_x = float(xs.min()), float(xs.max()) if xs.max() > xs.min() else float(xs.min()) + 1
    lo_y, hi_y = float(ys.min()), float(ys.max())
    if hi_y - lo_y < 1e-9:
        lo_y, hi_y = lo_y - 0.5, hi_y + 0.5
    colors = group_colors(len(series))
    for k, (name, (x, y)) in enumerate(zip(series, pts, strict=True)):
        u = x0 + (x - lo_x) / (hi_x - lo_x) * (x1 - x0)
        v = y1 - (y - lo_y) / (hi_y - lo_y) * (y1 - y0)
        line = np.round(np.stack([u, v], -1)).astype(np.int32)
        if len(line) > 1:
            cv2.polylines(out, [line], False, _color(colors[k]), 2, cv2.LINE_AA)
        elif len(line):
            cv2.circle(out, tuple(line[0]), 3, _color(colors[k]), -1)
        put_text(
            out, name, (x0 + 8 + 130 * (k % 3), height - 8 - 14 * (k // 3)), 0.38, _color(colors[k])
        )
    put_text(out, f"{hi_y:.3g}", (4, y0 + 10), 0.35)
    put_text(out, f"{lo_y:.3g}", (4, y1), 0.35)
    put_text(out, f"{lo_x:.0f}", (x0, y1 + 14), 0.35)
    put_text(out, f"{hi_x:.0f}", (x1 - 30, y1 + 14), 0.35)
    return out


def draw_keypoints(image: np.ndarray, kpts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Keypoints in no track as small grey dots, the others coloured by track length."""
    out = image.copy()
    top = max(3, int(lengths.max()) if len(lengths) else 3)
    colors = colormap((lengths - 2) / (top - 2))
    for k in np.flatnonzero(lengths < 2):
        cv2.circle(out, _pt(kpts[k]), 1 << SHIFT, GREY, -1, cv2.LINE_AA, SHIFT)
    for k in np.flatnonzero(lengths >= 2)[np.argsort(lengths[lengths >= 2], kind="stable")]:
        cv2.circle(out, _pt(kpts[k]), 3 << SHIFT, _color(colors[k]), -1, cv2.LINE_AA, SHIFT)
        cv2.circle(out, _pt(kpts[k]), 3 << SHIFT, BLACK, 1, cv2.LINE_AA, SHIFT)
    return out


def tracks_figure(
    out_dir: Path | str,
    name: str,
    image_dir: Path | str | None = None,
    source: str = "auto",
    model: int = 0,
    max_height: int = 720,
) -> tuple[np.ndarray, dict]:
    """An image's keypoints coloured by track length, from the 3D points of OUT/sparse/<model>
    (``source="model"``) or the intra-group tracks of OUT/tracks.h5 (``"group"``); ``"auto"``
    takes the model when the run has one."""
    out_dir = Path(out_dir)
    if source not in ("auto", "model", "group"):
        raise GroupmatchError(f"unknown track source {source!r}: use auto, model or group")
    feats = _features(out_dir, name)
    kpts = feats["keypoints"]
    if source == "auto":
        has_model = any(p.name.isdigit() for p in (out_dir / "sparse").glob("*"))
        source = "model" if has_model or not (out_dir / "tracks.h5").is_file() else "group"
    if source == "model":
        lengths = model_track_lengths(load_model(out_dir, model), name, len(kpts))
        what = f"3D points of sparse/{model}"
    else:
        path = out_dir / "tracks.h5"
        if not path.is_file():
            raise GroupmatchError(f"{path} does not exist: it is written by --matcher comatcher")
        lengths = group_track_lengths(path, name)
        what = "intra-group tracks"
    image = read_image(image_dir_of(out_dir, image_dir) / name)
    pic = draw_keypoints(image, kpts, lengths)
    pic, _ = _fit(pic, min(max_height, pic.shape[0]))
    if pic.shape[0] < 300:  # room for the histogram
        pic = np.vstack([pic, np.full((300 - pic.shape[0], *pic.shape[1:]), 255, np.uint8)])
    hist = draw_histogram(lengths, pic.shape[0])
    body = np.hstack([pic, hist])
    tracked = lengths[lengths >= 2]
    mean = float(tracked.mean()) if len(tracked) else 0.0
    title = [
        f"{name}: {plural(len(kpts), 'keypoint')}, {len(tracked)} in {what}",
        f"mean track length {mean:.2f} images",
    ]
    top = max(3, int(lengths.max()) if len(lengths) else 3)
    legend, _ = colorbar(body.shape[1], cv2.COLORMAP_VIRIDIS, "2", str(top), "track length")
    stats = {"keypoints": len(kpts), "tracked": len(tracked), "mean_length": mean}
    return np.vstack([title_bar(body.shape[1], title), body, legend]), stats
