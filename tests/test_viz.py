"""Pictures of a run: matches, groups and co-visibility, track lengths."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from groupmatch import viz
from groupmatch.errors import GroupmatchError
from groupmatch.grouping import group_images, read_names, validate_overlap, write_groups
from groupmatch.io import read_features, read_matches
from groupmatch.tracks import build_tracks, group_key, write_tracks
from groupmatch_cli.tools import viz as viz_cmd


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, Path]:
    """A real SIFT + NN run of 8 synthetic images, plus groups.json and tracks.h5 made from
    its verified matches; (OUT, image folder)."""
    from groupmatch.config import load_config
    from groupmatch.pipeline import reconstruct
    from groupmatch.synthetic import synthesize

    root = tmp_path_factory.mktemp("viz")
    synthesize(root / "scene", num_images=8, seed=1, size=(240, 180))
    conf = {"features": {"type": "sift", "max_keypoints": 512}, "matcher": {"type": "nn"}}
    out, images = root / "out", root / "scene" / "images"
    reconstruct(images, out, load_config(None, conf), progress=False)
    names = read_names(out / "images.txt")
    overlap = validate_overlap(np.load(out / "overlap.npy"), names, symmetrize="max")
    groups = group_images(overlap, max_size=3)
    write_groups(out / "groups.json", [[names[i] for i in g] for g in groups], {"min_overlap": 0.1})
    with pycolmap.Database.open(out / "database.db") as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for k, g in enumerate(groups):
            members = [names[i] for i in g]
            matches = {}
            for a in range(len(g)):
                for b in range(a + 1, len(g)):
                    tvg = db.read_two_view_geometry(ids[members[a]], ids[members[b]])
                    matches[(a, b)] = np.asarray(tvg.inlier_matches, np.int64).reshape(-1, 2)
            num = [len(read_features(out / "features.h5", n)["keypoints"]) for n in members]
            write_tracks(out / "tracks.h5", group_key(k), members, build_tracks(num, matches))
    return out, images


def test_colormap_and_group_colors():
    c = viz.colormap(np.array([0.0, 0.5, 1.0, 2.0, -1.0]))
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    ref = cv2.applyColorMap(np.array([[0], [128], [255]], np.uint8), cv2.COLORMAP_VIRIDIS)
    np.testing.assert_array_equal(c[:3], ref[:, 0, ::-1])
    np.testing.assert_array_equal(c[3], c[2])  # clipped
    np.testing.assert_array_equal(c[4], c[0])
    g = viz.group_colors(12)
    assert len({tuple(x) for x in g}) == 12


def test_database_inliers(run):
    out, _ = run
    with pycolmap.Database.open(out / "database.db") as db:
        i0, i1 = (db.read_image_with_name(n).image_id for n in ("000.png", "002.png"))
        inl = np.asarray(db.read_two_view_geometry(i0, i1).inlier_matches)
    matches, _ = read_matches(out / "matches.h5", "000.png", "002.png")
    mask = viz.database_inliers(out / "database.db", "000.png", "002.png", matches)
    assert mask.sum() == len(inl) > 20
    assert {tuple(m) for m in matches[mask]} == {tuple(m) for m in inl}
    # the other order gives the same matches, flipped
    mask_r = viz.database_inliers(out / "database.db", "002.png", "000.png", matches[:, ::-1])
    np.testing.assert_array_equal(mask_r, mask)
    assert viz.database_inliers(out / "nothing.db", "000.png", "002.png", matches) is None


def test_fundamental_inliers_separates_outliers():
    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (150, 3))
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    R, _ = cv2.Rodrigues(np.array([0.0, 0.2, 0.05]))
    x0 = (X @ K.T)[:, :2] / X[:, 2:]
    X1 = X @ R.T + [-1.0, 0.1, 0.2]
    x1 = (X1 @ K.T)[:, :2] / X1[:, 2:]
    outliers = rng.uniform([0, 0], [320, 240], (50, 2))
    kpts0 = np.vstack([x0, rng.uniform([0, 0], [320, 240], (50, 2))])
    kpts1 = np.vstack([x1, outliers])
    matches = np.stack([np.arange(200), np.arange(200)], -1)
    truth = np.arange(200) < 150
    mask = viz.fundamental_inliers(kpts0, kpts1, matches, max_error=1.0, seed=3)
    assert mask[truth].mean() > 0.97 and mask[~truth].mean() < 0.1
    np.testing.assert_array_equal(mask, viz.fundamental_inliers(kpts0, kpts1, matches, 1.0, 3))
    assert not viz.fundamental_inliers(kpts0, kpts1, matches[:7]).any()


def test_draw_matches_colours_and_layout():
    im0 = np.full((100, 120, 3), 128, np.uint8)
    im1 = np.full((50, 80, 3), 128, np.uint8)
    k0 = np.array([[10.5, 20.5], [60.5, 50.5], [100.5, 80.5]])
    k1 = np.array([[5.5, 5.5], [40.5, 25.5], [70.5, 40.5]])
    matches = np.array([[0, 0], [1, 1], [2, 2]])
    scores = np.array([0.2, 0.9, 0.5])
    inliers = np.array([True, True, False])
    fig = viz.draw_matches(im0, im1, k0, k1, matches, scores, inliers, ["title"], gap=10)
    title_h = 30
    # image 0 is scaled to image 1's height (50): factor 0.5, image 1 starts at 60 + 10
    assert fig.shape == (title_h + 50 + viz.BAR, 60 + 10 + 80, 3)
    best = viz.colormap(np.array([1.0]))[0]  # highest score -> top of the colour map
    low = viz.colormap(np.array([0.0]))[0]
    np.testing.assert_array_equal(fig[title_h + 25, 30], best)  # (60.5, 50.5) * 0.5 -> (30, 25)
    np.testing.assert_array_equal(fig[title_h + 25, 70 + 40], best)
    np.testing.assert_array_equal(fig[title_h + 10, 5], low)
    # the outlier is a red line, no dot: its middle is red-ish
    mid = ((100.5 * 0.5 + 70.5 + 70) / 2 - 0.5, (80.5 * 0.5 + 40.5) / 2 - 0.5)
    px = fig[title_h + int(round(mid[1])), int(round(mid[0]))].astype(int)
    assert px[0] > 150 and px[1] < 110 and px[2] < 110


def test_matches_figure(run):
    out, images = run
    fig, stats = viz.matches_figure(out, "000.png", "002.png", images)
    matches, _ = read_matches(out / "matches.h5", "000.png", "002.png")
    assert stats["matches"] == len(matches)
    assert stats["source"] == "two-view geometry of database.db"
    assert fig.ndim == 3 and fig.shape[1] == 240 * 2 + 10
    # no database: a fresh F-RANSAC agrees with COLMAP's verification on most matches
    mask_db = viz.database_inliers(out / "database.db", "000.png", "002.png", matches)
    f = [read_features(out / "features.h5", n)["keypoints"] for n in ("000.png", "002.png")]
    mask_f = viz.fundamental_inliers(f[0], f[1], matches, seed=0)
    assert (mask_db == mask_f).mean() > 0.9


def test_heatmap_order_and_outlines():
    overlap = np.array(
        [[1.0, 0.1, 0.9, 0.2], [0.1, 1.0, 0.3, 0.8], [0.9, 0.3, 1.0, 0.0], [0.2, 0.8, 0.0, 1.0]]
    )
    groups = [[2, 0], [1, 3]]
    heat = viz.draw_heatmap(overlap, groups, size=40)  # cells of 10 px, 8 px strip + 2
    order = [2, 0, 1, 3]
    for a in range(4):
        for b in range(4):
            px = heat[10 + 10 * a + 5, 10 + 10 * b + 5]
            want = viz.colormap(np.array([overlap[order[a], order[b]]]), cv2.COLORMAP_MAGMA)[0]
            np.testing.assert_array_equal(px, want)
    colors = viz.group_colors(2)
    np.testing.assert_array_equal(heat[2, 10 + 5], colors[0])  # top strip over group 0
    np.testing.assert_array_equal(heat[10 + 35, 2], colors[1])  # left strip by group 1
    np.testing.assert_array_equal(heat[10, 10 + 10], colors[0])  # outline of group 0's block
    np.testing.assert_array_equal(heat[10 + 20, 10 + 30], colors[1])


def test_graph_nodes_and_edges():
    overlap = np.zeros((6, 6))
    overlap[0, 1] = overlap[1, 0] = 0.5
    overlap[2, 3] = overlap[3, 2] = 0.05  # under the threshold
    groups = [[0, 1], [2, 3, 4]]
    size = 300
    img = viz.draw_graph(overlap, groups, 0.1, size)
    order, label = viz.group_order(6, groups)
    np.testing.assert_array_equal(order, [0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(label, [0, 0, 1, 1, 1, -1])
    pos = viz.circle_layout(6, order, size)
    colors = viz.group_colors(2)
    for i in range(6):
        x, y = (int(round(v)) for v in pos[i] + [3, 3])  # off the node's label
        want = colors[label[i]] if label[i] >= 0 else viz.GREY
        np.testing.assert_array_equal(img[y, x], want)
    # the intra-group edge 0-1 is drawn in its group's colour, 2-3 not at all
    mid01 = ((pos[0] + pos[1]) / 2).round().astype(int)
    np.testing.assert_array_equal(img[mid01[1], mid01[0]], colors[0])
    mid23 = ((pos[2] + pos[3]) / 2).round().astype(int)
    np.testing.assert_array_equal(img[mid23[1], mid23[0]], [255, 255, 255])


def test_groups_figure(run):
    out, _ = run
    fig, stats = viz.groups_figure(out, size=300)
    groups = json.loads((out / "groups.json").read_text())["groups"]
    assert stats["images"] == 8 and stats["groups"] == len(groups)
    overlap = np.load(out / "overlap.npy")
    sym = (overlap.astype(np.float64) + overlap.T) / 2  # in float64, as the figure reads it
    assert stats["edges"] == int((np.triu(sym, 1) > 0.1).sum())
    assert fig.shape[1] == 2 * (300 // 8 * 8 + 10) + 20


def test_track_lengths(run):
    out, _ = run
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    image = rec.find_image_with_name("003.png")
    n = len(read_features(out / "features.h5", "003.png")["keypoints"])
    lengths = viz.model_track_lengths(rec, "003.png", n)
    assert (lengths > 0).sum() == image.num_points3D > 50
    for k, p in enumerate(image.points2D):
        if p.has_point3D():
            assert lengths[k] == len(rec.points3D[p.point3D_id].track.elements) >= 2


def test_group_track_lengths(tmp_path):
    path = tmp_path / "tracks.h5"
    write_tracks(
        path,
        group_key(0),
        ["a", "b", "c"],
        [np.array([0, 1, -1, 2]), np.array([1, -1, 0]), np.array([0, 3, 3])],
    )
    write_tracks(path, group_key(1), ["d"], [np.array([-1, -1])])
    np.testing.assert_array_equal(viz.group_track_lengths(path, "a"), [3, 2, 0, 1])
    np.testing.assert_array_equal(viz.group_track_lengths(path, "c"), [3, 2, 2])
    np.testing.assert_array_equal(viz.group_track_lengths(path, "d"), [0, 0])
    with pytest.raises(GroupmatchError, match="e is in no group"):
        viz.group_track_lengths(path, "e")


def test_tracks_figure_sources(run):
    out, images = run
    rec = pycolmap.Reconstruction(out / "sparse" / "0")
    fig, stats = viz.tracks_figure(out, "003.png", images)
    assert stats["tracked"] == rec.find_image_with_name("003.png").num_points3D
    fig_g, stats_g = viz.tracks_figure(out, "003.png", images, source="group")
    lengths = viz.group_track_lengths(out / "tracks.h5", "003.png")
    assert stats_g["tracked"] == (lengths >= 2).sum()
    assert fig.shape[1] == 240 + 260


def test_cli(run, tmp_path):
    out, images = run
    runner = CliRunner()
    res = runner.invoke(
        viz_cmd,
        [
            "matches",
            str(out),
            "000.png",
            "001.png",
            "--images",
            str(images),
            "-o",
            str(tmp_path / "m.png"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "inliers (two-view geometry of database.db)" in res.output
    assert cv2.imread(str(tmp_path / "m.png")).shape[1] == 490
    res = runner.invoke(viz_cmd, ["groups", str(out), "-o", str(tmp_path / "g.png")])
    assert res.exit_code == 0, res.output
    assert cv2.imread(str(tmp_path / "g.png")) is not None
    res = runner.invoke(viz_cmd, ["groups", str(out), "-o", str(tmp_path / "g.JPG")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "g.JPG").read_bytes()[:3] == b"\xff\xd8\xff"  # a JPEG, as named
    res = runner.invoke(
        viz_cmd,
        [
            "tracks",
            str(out),
            "005.png",
            "--images",
            str(images),
            "-o",
            str(tmp_path / "t.png"),
            "--source",
            "group",
        ],
    )
    assert res.exit_code == 0, res.output
    assert cv2.imread(str(tmp_path / "t.png")) is not None


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["matches", "{out}", "000.png", "nope.png", "--images", "{images}"],
            "image 'nope.png' is not in",
        ),
        (
            ["matches", "{out}", "000.png", "001.png", "--images", "{out}/none"],
            "image folder .* does not exist",
        ),
        (
            ["tracks", "{out}", "000.png", "--images", "{images}", "--model", "4"],
            "sparse/4 is not a model",
        ),
        (["groups", "{out}/none"], "overlap.npy does not exist"),
    ],
)
def test_cli_errors(run, args, message, tmp_path):
    out, images = run
    args = [a.format(out=out, images=images) for a in args] + ["-o", str(tmp_path / "x.png")]
    res = CliRunner().invoke(viz_cmd, args)
    assert res.exit_code == 2, res.output
    assert res.output.startswith("error: ")
    assert not (tmp_path / "x.png").exists()
    assert re.search(message, res.output), res.output


def test_image_folder_comes_from_the_run(run, tmp_path):
    out, images = run
    # reconstruct records its image folder in state.json, so --images is optional ...
    res = CliRunner().invoke(
        viz_cmd, ["matches", str(out), "000.png", "001.png", "-o", str(tmp_path / "a.png")]
    )
    assert res.exit_code == 0, res.output
    # ... and an OUT without that record asks for it
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "state.json").write_text(json.dumps({"images": []}))
    res = CliRunner().invoke(
        viz_cmd, ["matches", str(copy), "000.png", "001.png", "-o", str(tmp_path / "b.png")]
    )
    assert res.exit_code == 2
    assert "does not record its image folder" in res.output


def test_pair_not_matched(run, tmp_path):
    out, images = run
    matches_path = tmp_path / "out"
    matches_path.mkdir()
    for name in ("features.h5", "images.txt"):
        (matches_path / name).symlink_to(out / name)
    with h5py.File(matches_path / "matches.h5", "w"):
        pass
    with pytest.raises(GroupmatchError, match="pair 000.png 001.png is not in .*pairs.txt"):
        viz.matches_figure(matches_path, "000.png", "001.png", images)


@pytest.mark.parametrize(
    "suffix, magic",
    [(".png", b"\x89PNG"), (".jpg", b"\xff\xd8\xff"), (".jpeg", b"\xff\xd8\xff"),
     (".webp", b"RIFF"), (".tif", b"II*\x00"), (".bmp", b"BM")],
)  # fmt: skip
def test_a_picture_is_written_in_the_format_its_name_gives(tmp_path, suffix, magic):
    image = np.zeros((20, 30, 3), np.uint8)
    image[:, :10] = (255, 0, 0)  # RGB: red on the left
    path = viz.write_picture(tmp_path / f"p{suffix}", image)
    assert path.read_bytes()[: len(magic)] == magic
    back = cv2.imread(str(path))[..., ::-1]
    assert back.shape == image.shape
    error = np.abs(back.astype(int) - image)
    lossless = suffix in (".png", ".tif", ".bmp")
    assert error.max() == 0 if lossless else error.mean() < 3  # JPEG, WebP: the colour edge
    assert error[10, 2].max() <= 3  # red stays red (the channels not swapped)
    with pytest.raises(GroupmatchError, match=r"cannot write a \.pdf picture"):
        viz.write_picture(tmp_path / "p.pdf", image)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
