"""OUT/report.html: a run's numbers, stage times and pictures, readable offline in a browser.

The pictures are PNG files in OUT/report/ (rewritten each time), linked relatively, so the
report and its folder can be moved together.
"""

from __future__ import annotations

import html
import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap

from . import viz
from .colmap_db import verified_pairs
from .errors import GroupmatchError
from .export import image_dir_of
from .text import plural

logger = logging.getLogger("groupmatch")

CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table.summary td { padding: 2px 14px 2px 0; } table.summary td.v { font-weight: 600; }
.bars { max-width: 720px; }
.bar { display: flex; align-items: center; margin: 3px 0; }
.bar .name { width: 110px; flex: none; }
.bar .value { width: 80px; flex: none; text-align: right; padding-right: 8px; }
.bar .fill { background: #3b7dd8; height: 16px; min-width: 1px; }
figure { margin: 1em 0; } figcaption { color: #555; font-size: 0.9em; }
img { max-width: 100%; border: 1px solid #ddd; }
pre { background: #f5f5f5; padding: 8px; font-size: 0.85em; }
.note { color: #a33; }
"""

SUMMARY_FIELDS = (
    ("registered", "registered images"),
    ("num_points3D", "3D points"),
    ("mean_track_length", "mean track length"),
    ("mean_reproj_error", "mean reprojection error (px)"),
    ("num_models", "models"),
    ("pairs", "pairs matched"),
    ("groups", "image groups"),
    ("group_sizes", "group sizes (size: count)"),
    ("intra_pairs", "pairs inside groups (LightGlue, connecting)"),
    ("passes", "CoMatcher passes"),
    ("pass_pairs", "pairs in CoMatcher passes"),
    ("pairwise_pairs", "pairs between groups matched pairwise"),
)


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    if isinstance(value, dict):
        return ", ".join(f"{k}: {v}" for k, v in value.items())
    return str(value)


def report_pairs(database: Path, max_pairs: int = 3) -> list[tuple[str, str, int]]:
    """Up to ``max_pairs`` verified pairs of the database, (name0, name1, inliers): the one with
    the most inliers, the median one and the one with the fewest."""
    if not database.is_file():
        return []
    ranked = sorted(
        ((a, b, c) for (a, b), c in verified_pairs(database).items()),
        key=lambda x: (-x[2], x[0], x[1]),
    )
    if not ranked:
        return []
    picks = np.unique(np.linspace(0, len(ranked) - 1, min(max_pairs, len(ranked))).round())
    return [ranked[k] for k in picks.astype(int)]


def _best_image(out_dir: Path) -> str | None:
    """The registered image of sparse/0 with the most 3D points."""
    try:
        rec = pycolmap.Reconstruction(out_dir / "sparse" / "0")
    except Exception:  # no model
        return None
    images = [rec.images[i] for i in rec.reg_image_ids()]
    return max(images, key=lambda im: (im.num_points3D, im.name)).name if images else None


def _figure(src: str, caption: str) -> str:
    return (
        f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _time_bars(timings: dict) -> str:
    if not timings:
        return "<p>-</p>"
    top = max(timings.values()) or 1.0
    rows = [
        f'<div class="bar"><span class="name">{html.escape(stage)}</span>'
        f'<span class="value">{seconds:.1f} s</span>'
        f'<span class="fill" style="width: {100 * seconds / top * 0.8:.1f}%"></span></div>'
        for stage, seconds in timings.items()
    ]
    total = f"<p>total {sum(timings.values()):.1f} s</p>"
    return '<div class="bars">' + "".join(rows) + "</div>" + total


def _groups_list(path: Path) -> str:
    """The image groups of Algorithm 1, one line each (groups of one together)."""
    if not path.is_file():
        return ""
    from .grouping import read_groups

    groups, _ = read_groups(path)
    multi = [g for g in groups if len(g) > 1]
    single = [g[0] for g in groups if len(g) == 1]
    lines = [
        f"<li>group {k}: {html.escape(', '.join(g))}</li>" for k, g in enumerate(multi, start=1)
    ]
    if single:
        lines.append(f"<li>alone: {html.escape(', '.join(single))}</li>")
    return f'<h2>Image groups</h2><ul class="groups">{"".join(lines)}</ul>'


def _pictures(out_dir: Path, image_dir: Path | None, max_pairs: int):
    """(section, file name, caption, draw) of every picture the run allows."""
    if (out_dir / "overlap.npy").is_file():

        def groups():
            fig, st = viz.groups_figure(out_dir)
            return fig, (
                f"{plural(st['images'], 'image')}, {plural(st['groups'], 'group')}, "
                f"{plural(st['edges'], 'pair')}"
            )

        yield "Groups and co-visibility", "groups.png", groups
    if image_dir is None:
        return
    for k, (a, b, _) in enumerate(report_pairs(out_dir / "database.db", max_pairs)):

        def matches(a=a, b=b):
            fig, st = viz.matches_figure(out_dir, a, b, image_dir)
            return fig, (
                f"{a} - {b}: {plural(st['matches'], 'match', 'matches')}, "
                f"{plural(st['inliers'], 'inlier')}"
            )

        yield "Matches", f"matches_{k}.png", matches
    name = _best_image(out_dir)
    if name is not None:

        def tracks():
            fig, st = viz.tracks_figure(out_dir, name, image_dir, source="model")
            return fig, (
                f"{name}: {st['tracked']} of {plural(st['keypoints'], 'keypoint')} in 3D points"
            )

        yield "Tracks", "tracks.png", tracks


def make_pictures(
    out_dir: Path, pic_dir: Path, image_dir: Path | None, max_pairs: int = 3
) -> tuple[list[tuple[str, str, str]], list[str]]:
    """Draw the report's pictures into ``pic_dir``: (section, file name, caption) of each, and
    notes on what is missing. A picture that cannot be drawn becomes a note, not an error."""
    items, notes = [], []
    if image_dir is None:
        notes.append("no image folder given: match and track pictures left out")
    for section, file_name, draw in _pictures(out_dir, image_dir, max_pairs):
        try:
            fig, caption = draw()
        except GroupmatchError as exc:
            notes.append(f"{file_name} left out: {exc}")
            continue
        viz.write_picture(pic_dir / file_name, fig)
        items.append((section, file_name, caption))
    return items, notes


def write_report(
    out_dir: Path | str, image_dir: Path | str | None = None, max_pairs: int = 3
) -> Path:
    """Write OUT/report.html and its pictures in OUT/report/; returns the HTML file's path.

    ``image_dir`` defaults to the one recorded in OUT/state.json; without one the report has no
    match or track pictures.
    """
    out_dir = Path(out_dir)
    summary_path = out_dir / "summary.json"
    if not summary_path.is_file():
        raise GroupmatchError(f"{summary_path} does not exist: run 'groupmatch reconstruct' first")
    summary = json.loads(summary_path.read_text())
    try:
        images = image_dir_of(out_dir, image_dir)
    except GroupmatchError:
        if image_dir is not None:
            raise
        images = None

    pic_dir = out_dir / "report"
    tmp_dir = out_dir / "report.tmp"
    shutil.rmtree(tmp_dir, ignore_errors=True)
    tmp_dir.mkdir()
    items, notes = make_pictures(out_dir, tmp_dir, images, max_pairs)
    shutil.rmtree(pic_dir, ignore_errors=True)
    os.replace(tmp_dir, pic_dir)

    rows = "".join(
        f'<tr><td>{html.escape(label)}</td><td class="v">{_fmt(summary.get(key))}'
        + (f" / {summary.get('total')}" if key == "registered" else "")
        + "</td></tr>"
        for key, label in SUMMARY_FIELDS
        if key in summary
    )
    sections, current = [], None
    for section, file_name, caption in items:
        if section != current:
            sections.append(f"<h2>{html.escape(section)}</h2>")
            current = section
        sections.append(_figure(f"{pic_dir.name}/{file_name}", caption))
    config_path = out_dir / "config.yaml"
    config = config_path.read_text() if config_path.is_file() else ""
    skipped = summary.get("skipped_images") or []
    body = [
        f"<h1>groupmatch report: {html.escape(out_dir.resolve().name)}</h1>",
        f'<table class="summary">{rows}</table>',
        *(
            [f'<p class="note">error: {html.escape(summary["error"])}</p>']
            if "error" in summary
            else []
        ),
        *(f'<p class="note">{html.escape(n)}</p>' for n in notes),
        *(
            [f'<p class="note">skipped images: {html.escape(", ".join(map(str, skipped)))}</p>']
            if skipped
            else []
        ),
        "<h2>Stage times</h2>",
        _time_bars(summary.get("timings", {})),
        _groups_list(out_dir / "groups.json"),
        *sections,
        "<h2>Configuration</h2>",
        f"<pre>{html.escape(config)}</pre>",
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>groupmatch report</title><style>{CSS}</style></head>\n<body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )
    path = out_dir / "report.html"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, path)
    logger.info("report: %s", path)
    return path
