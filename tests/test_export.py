"""Exports (COLMAP text, PLY, nerfstudio transforms.json) and hloc's reading of our h5 files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from groupmatch.errors import GroupmatchError
from groupmatch.export import (
    APPLIED_TRANSFORM,
    export,
    nerfstudio_camera,
    point_cloud,
    read_ply,
    write_ply,
)
from groupmatch_cli.tools import export as export_cmd

W, H = 64, 48
CAMERAS = {
    "SIMPLE_PINHOLE": [50.0, 32.2, 23.7],
    "PINHOLE": [52.0, 49.0, 31.5, 24.5],
    "SIMPLE_RADIAL": [50.0, 32.0, 24.0, -0.05],
    "RADIAL": [51.0, 31.0, 25.0, -0.04, 0.01],
    "OPENCV": [52.0, 50.0, 32.5, 23.5, -0.05, 0.01, 0.002, -0.001],
    "OPENCV_FISHEYE": [40.0, 41.0, 32.0, 24.0, 0.02, -0.01, 0.003, -0.001],
}


def rotation(rng: np.random.Generator, max_angle: float) -> pycolmap.Rotation3d:
    axis = rng.normal(size=3)
    angle = rng.uniform(-max_angle, max_angle)
    R, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * angle)
    return pycolmap.Rotation3d(R)


def make_model(
    out_dir: Path, models: tuple[str, ...], num_images: int = 5, num_points: int = 60, seed=0
) -> pycolmap.Reconstruction:
    """A random model in OUT/sparse/0: cameras of ``models`` (images cycle through them),
    coloured points in front of every camera, each observed where it projects; and the images."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    for k, model in enumerate(models, start=1):
        cam = pycolmap.Camera(model=model, width=W, height=H, params=CAMERAS[model], camera_id=k)
        rec.add_camera_with_trivial_rig(cam)
    xyz = rng.uniform([-1, -1, 4], [1, 1, 6], (num_points, 3))
    colors = rng.integers(0, 256, (num_points, 3), dtype=np.uint8)
    ids = [rec.add_point3D(x, pycolmap.Track(), c) for x, c in zip(xyz, colors, strict=True)]
    image_dir = out_dir.parent / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    for i in range(1, num_images + 1):
        pose = pycolmap.Rigid3d(rotation(rng, 0.15), rng.uniform(-0.5, 0.5, 3))
        camera_id = (i - 1) % len(models) + 1
        cam = rec.cameras[camera_id]
        uv = cam.img_from_cam(xyz @ pose.rotation.matrix().T + pose.translation)
        image = pycolmap.Image(
            name=f"img{i:02d}.png",
            camera_id=camera_id,
            image_id=i,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv]),
        )
        rec.add_image_with_trivial_frame(image, pose)
        for k, pid in enumerate(ids):
            rec.add_observation(pid, pycolmap.TrackElement(i, k))
        cv2.imwrite(str(image_dir / image.name), np.zeros((H, W, 3), np.uint8))
    (out_dir / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(out_dir / "sparse" / "0"))
    return pycolmap.Reconstruction(out_dir / "sparse" / "0")


def ns_project(intr: dict, c2w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """nerfstudio's pinhole + OpenCV / fisheye distortion projection of world points (N, 3)."""
    p = (np.linalg.inv(c2w) @ np.c_[x, np.ones(len(x))].T).T[:, :3]
    u, v = p[:, 0] / -p[:, 2], p[:, 1] / p[:, 2]  # OpenGL camera: looks down -z, y up
    k1, k2, k3, k4 = (intr.get(k, 0.0) for k in ("k1", "k2", "k3", "k4"))
    p1, p2 = intr.get("p1", 0.0), intr.get("p2", 0.0)
    if intr["camera_model"] == "OPENCV_FISHEYE":
        r = np.hypot(u, v)
        t = np.arctan(r)
        scale = t * (1 + k1 * t**2 + k2 * t**4 + k3 * t**6 + k4 * t**8) / r
        u, v = u * scale, v * scale
    else:
        r2 = u**2 + v**2
        radial = 1 + k1 * r2 + k2 * r2**2
        u, v = (
            u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u**2),
            v * radial + p1 * (r2 + 2 * v**2) + 2 * p2 * u * v,
        )
    return np.stack([intr["fl_x"] * u + intr["cx"], intr["fl_y"] * v + intr["cy"]], -1)


@pytest.fixture
def run_dir(tmp_path) -> Path:
    out = tmp_path / "out"
    make_model(out, ("OPENCV", "PINHOLE"))
    return out


def test_colmap_text_round_trip(run_dir, tmp_path):
    path = export(run_dir, "colmap-text", tmp_path / "text")
    binary = pycolmap.Reconstruction(run_dir / "sparse" / "0")
    text = pycolmap.Reconstruction(path)
    assert sorted(p.name for p in path.iterdir()) == sorted(
        ["cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt"]
    )
    assert text.num_reg_images() == binary.num_reg_images() == 5
    for i, im in binary.images.items():
        other = text.images[i]
        assert other.name == im.name and other.camera_id == im.camera_id
        np.testing.assert_allclose(
            other.cam_from_world().matrix(), im.cam_from_world().matrix(), atol=1e-12
        )
        np.testing.assert_allclose(
            [p.xy for p in other.points2D], [p.xy for p in im.points2D], atol=1e-9
        )
    for k, cam in binary.cameras.items():
        assert text.cameras[k].model == cam.model
        np.testing.assert_allclose(text.cameras[k].params, cam.params, atol=1e-12)
    xyz, rgb = point_cloud(binary)
    xyz_t, rgb_t = point_cloud(text)
    np.testing.assert_allclose(xyz_t, xyz, atol=1e-12)
    np.testing.assert_array_equal(rgb_t, rgb)
    for pid, p in binary.points3D.items():
        elems = sorted((e.image_id, e.point2D_idx) for e in text.points3D[pid].track.elements)
        assert elems == sorted((e.image_id, e.point2D_idx) for e in p.track.elements)


def test_ply_round_trip(run_dir, tmp_path):
    path = export(run_dir, "ply", tmp_path / "cloud" / "points.ply")
    rec = pycolmap.Reconstruction(run_dir / "sparse" / "0")
    xyz, rgb = point_cloud(rec)
    data = read_ply(path)
    assert list(data) == ["x", "y", "z", "red", "green", "blue"]
    assert len(data["x"]) == rec.num_points3D() == 60
    np.testing.assert_allclose(np.stack([data[k] for k in "xyz"], -1), xyz, rtol=1e-6)
    np.testing.assert_array_equal(np.stack([data[k] for k in ("red", "green", "blue")], -1), rgb)
    # an independent reader: COLMAP's own PLY import
    other = pycolmap.Reconstruction()
    other.import_PLY(str(path))
    xyz_c, rgb_c = point_cloud(other)
    order = np.lexsort(xyz.T)
    order_c = np.lexsort(xyz_c.T)
    np.testing.assert_allclose(xyz_c[order_c], xyz[order], rtol=1e-6)
    np.testing.assert_array_equal(rgb_c[order_c], rgb[order])


def test_read_ply_ascii_and_pycolmap_binary(run_dir, tmp_path):
    rec = pycolmap.Reconstruction(run_dir / "sparse" / "0")
    xyz, rgb = point_cloud(rec)
    ascii_path = tmp_path / "a.ply"
    header = f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\n"
    header += "property double x\nproperty double y\nproperty double z\n"
    header += "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    rows = "".join(
        f"{a!r} {b!r} {c!r} {r} {g} {b_}\n"
        for (a, b, c), (r, g, b_) in zip(xyz.tolist(), rgb.tolist(), strict=True)
    )
    ascii_path.write_text(header + rows)
    data = read_ply(ascii_path)
    np.testing.assert_array_equal(np.stack([data[k] for k in "xyz"], -1), xyz)
    np.testing.assert_array_equal(data["red"], rgb[:, 0])
    colmap_path = tmp_path / "c.ply"
    rec.export_PLY(str(colmap_path))
    data = read_ply(colmap_path)
    assert len(data["x"]) == len(xyz)
    assert sorted(map(tuple, np.stack([data[k] for k in ("red", "green", "blue")], -1))) == sorted(
        map(tuple, rgb)
    )


@pytest.mark.parametrize("model", list(CAMERAS))
def test_nerfstudio_poses_and_projection(tmp_path, model):
    out = tmp_path / "run" / "out"
    rec = make_model(out, (model, "PINHOLE"), seed=1)
    dest = tmp_path / "ns"
    path = export(out, "nerfstudio", dest, image_dir=out.parent / "images")
    data = json.loads(path.read_text())
    assert data["applied_transform"] == APPLIED_TRANSFORM.tolist()
    assert len(data["frames"]) == 5
    assert "fl_x" not in data  # two cameras: intrinsics per frame
    A = APPLIED_TRANSFORM
    xyz, rgb = point_cloud(rec)
    xyz_ns = xyz @ A[:, :3].T + A[:, 3]
    for frame in data["frames"]:
        image = rec.images[frame["colmap_im_id"]]
        assert (dest / frame["file_path"]).resolve() == (
            out.parent / "images" / image.name
        ).resolve()
        c2w = np.array(frame["transform_matrix"])
        assert c2w.shape == (4, 4)
        np.testing.assert_allclose(c2w[3], [0, 0, 0, 1])
        np.testing.assert_allclose(np.linalg.det(c2w[:3, :3]), 1.0, atol=1e-9)
        np.testing.assert_allclose(c2w[:3, 3], A[:, :3] @ image.projection_center(), atol=1e-9)
        # the camera looks along its -z axis, towards the points
        centre = c2w[:3, 3]
        assert np.all((xyz_ns - centre) @ -c2w[:3, 2] > 0)
        expected = np.array([image.project_point(x) for x in xyz])
        np.testing.assert_allclose(ns_project(frame, c2w, xyz_ns), expected, atol=1e-6)
        cam = rec.cameras[image.camera_id]
        assert (frame["w"], frame["h"]) == (cam.width, cam.height)
        assert frame["camera_model"] == (
            "PINHOLE"
            if "PINHOLE" in cam.model.name
            else "OPENCV_FISHEYE"
            if "FISHEYE" in cam.model.name
            else "OPENCV"
        )
    ply = read_ply(dest / data["ply_file_path"])
    np.testing.assert_allclose(np.stack([ply[k] for k in "xyz"], -1), xyz_ns, rtol=1e-6)
    np.testing.assert_array_equal(ply["green"], rgb[:, 1])


def test_nerfstudio_shared_camera_at_top_level(tmp_path):
    out = tmp_path / "out"
    make_model(out, ("SIMPLE_RADIAL",))
    data = json.loads(
        export(out, "nerfstudio", tmp_path / "ns", image_dir=tmp_path / "images").read_text()
    )
    assert data["camera_model"] == "OPENCV"
    assert (data["fl_x"], data["fl_y"], data["cx"], data["cy"]) == (50.0, 50.0, 32.0, 24.0)
    assert (data["k1"], data["k2"], data["p1"], data["p2"]) == (-0.05, 0.0, 0.0, 0.0)
    assert (data["w"], data["h"]) == (W, H)
    assert all("fl_x" not in f for f in data["frames"])
    assert [f["file_path"] for f in data["frames"]] == [
        f"../images/img{i:02d}.png" for i in range(1, 6)
    ]


def test_nerfstudio_image_dir_from_state(run_dir, tmp_path):
    with pytest.raises(GroupmatchError, match="pass --images DIR"):
        export(run_dir, "nerfstudio", tmp_path / "ns")
    (run_dir / "state.json").write_text(json.dumps({"image_dir": str(tmp_path / "images")}))
    assert export(run_dir, "nerfstudio", tmp_path / "ns").name == "transforms.json"
    (tmp_path / "images" / "img03.png").unlink()
    with pytest.raises(GroupmatchError, match="img03.png does not exist"):
        export(run_dir, "nerfstudio", tmp_path / "ns2")


def test_unsupported_camera_model():
    cam = pycolmap.Camera(model="FULL_OPENCV", width=W, height=H, params=[50.0] * 12)
    with pytest.raises(GroupmatchError, match="FULL_OPENCV, which transforms.json cannot"):
        nerfstudio_camera(cam)


def test_errors(run_dir, tmp_path):
    with pytest.raises(GroupmatchError, match="unknown export format 'obj'"):
        export(run_dir, "obj", tmp_path / "x")
    with pytest.raises(GroupmatchError, match=r"sparse/2 is not a model: choose --model from 0"):
        export(run_dir, "ply", tmp_path / "x.ply", model=2)
    empty = tmp_path / "empty"
    (empty / "sparse").mkdir(parents=True)
    with pytest.raises(GroupmatchError, match="holds no model: run 'groupmatch reconstruct"):
        export(empty, "ply", tmp_path / "x.ply")
    export(run_dir, "ply", tmp_path / "x.ply")
    with pytest.raises(GroupmatchError, match=r"x.ply exists: pass --overwrite"):
        export(run_dir, "ply", tmp_path / "x.ply")
    export(run_dir, "ply", tmp_path / "x.ply", overwrite=True)
    export(run_dir, "colmap-text", tmp_path / "t")
    with pytest.raises(GroupmatchError, match=r"cameras.txt exists: pass --overwrite"):
        export(run_dir, "colmap-text", tmp_path / "t")
    export(run_dir, "colmap-text", tmp_path / "t", overwrite=True)
    with pytest.raises(GroupmatchError, match="is a file: colmap-text writes a folder"):
        export(run_dir, "colmap-text", tmp_path / "x.ply")
    images = run_dir.parent / "images"
    export(run_dir, "nerfstudio", tmp_path / "ns", image_dir=images)
    with pytest.raises(GroupmatchError, match=r"transforms.json exists: pass --overwrite"):
        export(run_dir, "nerfstudio", tmp_path / "ns", image_dir=images)


def test_colmap_text_refuses_names_with_spaces(run_dir, tmp_path):
    """COLMAP's text reader stops a name at its first space, so such a model would read back
    wrong; nerfstudio's JSON holds the names as they are."""
    rec = pycolmap.Reconstruction(run_dir / "sparse" / "0")
    rec.images[2].name = "my photo.png"
    spaced = tmp_path / "spaced" / "out"
    (spaced / "sparse" / "0").mkdir(parents=True)
    rec.write_binary(str(spaced / "sparse" / "0"))
    with pytest.raises(GroupmatchError) as err:
        export(spaced, "colmap-text", tmp_path / "t")
    assert str(err.value) == (
        "image name 'my photo.png' (1 such) holds a space, which COLMAP's text format cannot "
        "hold: rename the photos, or read the binary model OUT/sparse/N"
    )
    assert not (tmp_path / "t").exists()
    shutil.copy(tmp_path / "images" / "img02.png", tmp_path / "images" / "my photo.png")
    data = json.loads(
        export(spaced, "nerfstudio", tmp_path / "ns", image_dir=tmp_path / "images").read_text()
    )
    assert "../images/my photo.png" in [f["file_path"] for f in data["frames"]]


def test_cli(run_dir, tmp_path):
    runner = CliRunner()
    res = runner.invoke(
        export_cmd, [str(run_dir), "--format", "ply", "-o", str(tmp_path / "p.ply")]
    )
    assert res.exit_code == 0, res.output
    assert len(read_ply(tmp_path / "p.ply")["x"]) == 60
    res = runner.invoke(
        export_cmd, [str(run_dir), "--format", "ply", "-o", str(tmp_path / "p.ply")]
    )
    assert res.exit_code == 2
    assert res.output.startswith("error: ") and "--overwrite" in res.output
    res = runner.invoke(export_cmd, [str(run_dir), "--format", "obj", "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "'obj' is not one of" in res.output
    res = runner.invoke(
        export_cmd,
        [str(run_dir), "--format", "nerfstudio", "-o", str(tmp_path / "ns"), "--model", "1"],
    )
    assert res.exit_code == 2 and "sparse/1 is not a model" in res.output


def test_write_ply_is_atomic_and_empty_ok(tmp_path):
    path = write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert len(read_ply(path)["x"]) == 0
    assert not (tmp_path / "e.ply.tmp").exists()


# --- hloc interop ----------------------------------------------------------------------------
# hloc's readers, re-implemented from its conventions (hloc itself is not a dependency).


def hloc_names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def hloc_find_pair(hfile: h5py.File, name0: str, name1: str) -> tuple[str, bool]:
    for pair, reverse in (
        (hloc_names_to_pair(name0, name1), False),
        (hloc_names_to_pair(name1, name0), True),
    ):
        if pair in hfile:
            return pair, reverse
    raise ValueError(f"no pair {name0} {name1}")


def hloc_get_matches(path: Path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(path, "r", libver="latest") as hfile:
        pair, reverse = hloc_find_pair(hfile, name0, name1)
        matches = hfile[pair]["matches0"].__array__()
        scores = hfile[pair]["matching_scores0"].__array__()
    idx = np.where(matches != -1)[0]
    matches = np.stack([idx, matches[idx]], -1)
    if reverse:
        matches = np.flip(matches, -1)
    return matches, scores[idx]


def hloc_get_keypoints(path: Path, name: str) -> np.ndarray:
    with h5py.File(path, "r", libver="latest") as hfile:
        return hfile[name]["keypoints"].__array__()


@pytest.fixture(scope="module")
def nested_run(tmp_path_factory) -> tuple[Path, list[str]]:
    """SIFT features and NN matches of 3 synthetic images stored under sub-folders."""
    from groupmatch.features import extract
    from groupmatch.matching import NearestNeighborMatcher, match_pairs
    from groupmatch.synthetic import synthesize

    root = tmp_path_factory.mktemp("hloc")
    synthesize(root / "scene", num_images=3, seed=2, size=(160, 120))
    names = ["a/000.png", "a/b/001.png", "c/002.png"]
    for k, name in enumerate(names):
        (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(root / "scene" / "images" / f"{k:03d}.png", root / "images" / name)
    out = root / "out"
    out.mkdir()
    conf = {"type": "sift", "max_keypoints": 256, "resize_max": None}
    features, names, _ = extract(root / "images", out / "features.h5", conf, names, progress=False)
    pairs = [(names[0], names[1]), (names[2], names[1])]
    matcher = NearestNeighborMatcher({"ratio_test": 0.9})
    match_pairs(matcher, features, pairs, out / "matches.h5", progress=False)
    return out, names


def test_hloc_reads_features(nested_run):
    out, names = nested_run
    path = out / "features.h5"
    with h5py.File(path, "r") as fd:
        # names with '/' are nested groups, as h5py makes them in hloc
        assert isinstance(fd["a"], h5py.Group) and isinstance(fd["a"]["b"]["001.png"], h5py.Group)
        for name in names:
            grp = fd[name]
            kpts = grp["keypoints"][()]
            desc = grp["descriptors"][()]
            assert kpts.ndim == 2 and kpts.shape[1] == 2 and 0 < len(kpts) <= 256
            assert desc.shape == (128, len(kpts))  # hloc's (D, N)
            assert grp["scores"].shape == (len(kpts),)
            w, h = grp["image_size"][()]
            assert (w, h) == (160, 120)
            assert kpts.min() >= 0 and kpts[:, 0].max() <= w and kpts[:, 1].max() <= h
            np.testing.assert_array_equal(hloc_get_keypoints(path, name), kpts)


def test_hloc_reads_matches(nested_run):
    from groupmatch.io import read_features, read_matches

    out, names = nested_run
    path = out / "matches.h5"
    with h5py.File(path, "r") as fd:
        assert "a-000.png" in fd and "a-b-001.png" in fd["a-000.png"]
        assert fd["c-002.png"]["a-b-001.png"]["matches0"].dtype == np.int32
    for a, b in [(names[0], names[1]), (names[1], names[0]), (names[2], names[1])]:
        m_hloc, s_hloc = hloc_get_matches(path, a, b)
        m, s = read_matches(path, a, b)
        assert len(m) > 20
        np.testing.assert_array_equal(m_hloc, m)
        np.testing.assert_array_equal(s_hloc, s)
        n0, n1 = (len(read_features(out / "features.h5", n)["keypoints"]) for n in (a, b))
        assert m[:, 0].max() < n0 and m[:, 1].max() < n1
        assert len(np.unique(m[:, 1])) == len(m)  # one-to-one
    with pytest.raises(ValueError):
        hloc_get_matches(path, names[0], names[2])
