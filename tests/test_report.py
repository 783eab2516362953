"""OUT/report.html: contents, pictures, and that a real browser renders it with its images."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from groupmatch.errors import GroupmatchError
from groupmatch.report import report_pairs, write_report
from groupmatch_cli.tools import report as report_cmd

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """A real SIFT + NN run of 6 synthetic images: (OUT, image folder)."""
    from groupmatch.config import load_config
    from groupmatch.pipeline import reconstruct
    from groupmatch.synthetic import synthesize

    root = tmp_path_factory.mktemp("report")
    synthesize(root / "scene", num_images=6, seed=3, size=(200, 150))
    conf = {"features": {"type": "sift", "max_keypoints": 512}, "matcher": {"type": "nn"}}
    out, images = root / "out", root / "scene" / "images"
    reconstruct(images, out, load_config(None, conf), progress=False)
    return out, images


def img_sources(page: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', page)


def test_report_pairs(run):
    out, _ = run
    with pycolmap.Database.open(out / "database.db") as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, counts = db.read_two_view_geometry_num_inliers()
    inliers = sorted((c for c in counts if c > 0), reverse=True)
    picks = report_pairs(out / "database.db", 3)
    assert [p[2] for p in picks] == [inliers[0], inliers[(len(inliers) - 1) // 2], inliers[-1]]
    assert all(a in names.values() and b in names.values() for a, b, _ in picks)
    assert len(report_pairs(out / "database.db", 1)) == 1
    assert report_pairs(out / "missing.db") == []


def test_verified_pairs_read_the_database_tables(run):
    import sqlite3

    from groupmatch.colmap_db import verified_pairs

    out, _ = run
    with sqlite3.connect(out / "database.db") as db:
        names = dict(db.execute("SELECT image_id, name FROM images"))
        rows = db.execute("SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0").fetchall()
    # COLMAP's pair id: image_id1 * 2147483647 + image_id2, with image_id1 < image_id2
    expected = {tuple(sorted((names[p // 2147483647], names[p % 2147483647]))): n for p, n in rows}
    assert len(expected) >= 5
    assert verified_pairs(out / "database.db") == expected
    cut = sorted(expected.values())[len(expected) // 2]
    assert verified_pairs(out / "database.db", cut) == {
        k: n for k, n in expected.items() if n >= cut
    }


def test_write_report(run):
    out, images = run
    path = write_report(out, images)
    assert path == out / "report.html"
    page = path.read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert f"{summary['registered']} / {summary['total']}" in page
    assert f">{summary['num_points3D']}<" in page
    for stage, seconds in summary["timings"].items():
        assert (
            f'<span class="name">{stage}</span><span class="value">{seconds:.1f} s</span>' in page
        )
    top = max(summary["timings"].values())
    widths = [float(w) for w in re.findall(r'class="fill" style="width: ([\d.]+)%"', page)]
    want = [80 * s / top for s in summary["timings"].values()]
    np.testing.assert_allclose(widths, want, atol=0.051)
    srcs = img_sources(page)
    assert srcs == [
        "report/groups.png",
        "report/matches_0.png",
        "report/matches_1.png",
        "report/matches_2.png",
        "report/tracks.png",
    ]
    assert sorted(p.name for p in (out / "report").iterdir()) == sorted(Path(s).name for s in srcs)
    for src in srcs:
        assert cv2.imread(str(out / src)) is not None
    assert not (out / "report.tmp").exists() and not (out / "report.html.tmp").exists()
    assert html.escape((out / "config.yaml").read_text()) in page


def test_report_lists_the_groups_and_what_matched(run, tmp_path):
    from groupmatch.grouping import write_groups

    out, images = run
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report*"))
    write_groups(copy / "groups.json", [["001.png", "000.png"], ["002.png"], ["003.png"]], {})
    summary = json.loads((copy / "summary.json").read_text())
    summary.update(groups=3, group_sizes={"1": 2, "2": 1}, intra_pairs=1, passes=2, pass_pairs=4)
    summary["pairwise_pairs"] = 3
    (copy / "summary.json").write_text(json.dumps(summary))
    page = write_report(copy, images).read_text()
    assert "<li>group 1: 001.png, 000.png</li><li>alone: 002.png, 003.png</li>" in page
    assert '<td>group sizes (size: count)</td><td class="v">1: 2, 2: 1</td>' in page
    assert '<td>pairs in CoMatcher passes</td><td class="v">4</td>' in page


def test_report_without_images_and_stale_pictures(run, tmp_path):
    out, images = run
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report*"))
    (copy / "state.json").write_text('{"images": []}')  # a run that does not record its images
    (copy / "report").mkdir()
    (copy / "report" / "matches_7.png").write_bytes(b"old")
    page = write_report(copy).read_text()
    assert img_sources(page) == ["report/groups.png"]
    assert "no image folder given" in page
    assert [p.name for p in (copy / "report").iterdir()] == ["groups.png"]
    with pytest.raises(GroupmatchError, match="image folder .* does not exist"):
        write_report(copy, tmp_path / "none")
    (copy / "summary.json").unlink()
    with pytest.raises(GroupmatchError, match="summary.json does not exist: run 'groupmatch"):
        write_report(copy, images)


def test_cli(run, tmp_path):
    out, images = run
    res = CliRunner().invoke(report_cmd, [str(out), "--images", str(images)])
    assert res.exit_code == 0, res.output
    assert str(out / "report.html") in res.output
    res = CliRunner().invoke(report_cmd, [str(tmp_path)])
    assert res.exit_code == 2 and res.output.startswith("error: ")


def chromium(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
        )


CHECK = """<script>
window.addEventListener("load", () => {
  const imgs = Array.from(document.images);
  const ok = imgs.filter((i) => i.complete && i.naturalWidth > 0);
  document.title = "images " + ok.length + "/" + imgs.length + " widths " +
    imgs.map((i) => i.naturalWidth).join(",");
});
</script>
"""


@pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)"
)
def test_renders_in_chromium(run, tmp_path):
    out, images = run
    page = write_report(out, images).read_text()
    srcs = img_sources(page)
    # a copy next to the report (so its relative links hold) that reports what loaded
    check = out / "report_check.html"
    check.write_text(page.replace("</body>", CHECK + "</body>"))
    try:
        res = chromium("--virtual-time-budget=5000", "--dump-dom", check.as_uri())
    finally:
        check.unlink()
    title = re.search(r"<title>(.*?)</title>", res.stdout)
    assert title, res.stderr[-2000:]
    widths = [int(cv2.imread(str(out / s)).shape[1]) for s in srcs]
    assert title.group(1) == f"images {len(srcs)}/{len(srcs)} widths " + ",".join(map(str, widths))

    shot = tmp_path / "shot.png"
    chromium(f"--screenshot={shot}", "--window-size=1200,1600", (out / "report.html").as_uri())
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1600, 1200)
    # text, bars and pictures: far from a blank page, and the bar colour is on it
    assert (img < 250).any(-1).mean() > 0.05
    bar = np.array([0xD8, 0x7D, 0x3B])  # #3b7dd8 in BGR
    assert (np.abs(img.astype(int) - bar).sum(-1) < 10).sum() > 500


def test_missing_image_breaks_the_check(run, tmp_path):
    """The browser check can fail: a report whose picture is missing is caught."""
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    out, images = run
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report*"))
    page = write_report(copy, images).read_text()
    (copy / "report" / "groups.png").unlink()
    check = copy / "check.html"
    check.write_text(page.replace("</body>", CHECK + "</body>"))
    res = chromium("--virtual-time-budget=5000", "--dump-dom", check.as_uri())
    n = len(img_sources(page))
    assert f"<title>images {n - 1}/{n} widths 0," in res.stdout


def test_broken_picture_becomes_a_note(run, tmp_path):
    out, images = run
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report*"))
    np.save(copy / "overlap.npy", np.full((3, 3), 2.0))  # not a valid overlap of 6 images
    page = write_report(copy, images).read_text()
    assert "groups.png left out: " in page and "overlap values must be in [0, 1]" in page
    assert img_sources(page)[0] == "report/matches_0.png"
    assert not (copy / "report" / "groups.png").exists()
