from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from groupmatch.errors import GroupmatchError
from groupmatch.synthetic import intrinsics, synthesize
from groupmatch.synthetic.geometry import (
    load_ground_truth,
    project,
    project_keypoints,
    sample_depth,
    true_matches,
    unproject,
)
from groupmatch.synthetic.render import render_view
from groupmatch.synthetic.scene import build_scene, camera_poses

DATASETS = Path(__file__).parents[1].parent / "shared" / "datasets"
SIZE = (160, 120)


@pytest.fixture(scope="module")
def scene8(tmp_path_factory) -> Path:
    return synthesize(tmp_path_factory.mktemp("s8"), 8, seed=3, size=SIZE)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_determinism(tmp_path):
    a = _files(synthesize(tmp_path / "a", 3, seed=5, size=SIZE))
    b = _files(synthesize(tmp_path / "b", 3, seed=5, size=SIZE))
    c = _files(synthesize(tmp_path / "c", 3, seed=6, size=SIZE))
    assert sorted(a) == sorted(b) == sorted(c)
    # images, depths, cameras/images/points3D/overlap/covisibility, synth.json
    assert len(a) == 3 + 3 + 5 + 1
    assert a == b
    for key in ("images/000.png", "depth/000.npy", "gt/images.txt"):
        assert a[key] != c[key]


def test_gt_loads_with_pycolmap(scene8):
    rec = pycolmap.Reconstruction(scene8 / "gt")
    assert rec.num_images() == 8 and rec.num_points3D() == 0
    names = sorted(p.name for p in (scene8 / "images").iterdir())
    assert names == [f"{k:03d}.png" for k in range(8)]
    assert sorted(img.name for img in rec.images.values()) == names
    K = intrinsics(*SIZE)
    gt = load_ground_truth(scene8)
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        assert cam.model == pycolmap.CameraModelId.PINHOLE
        assert (cam.width, cam.height) == SIZE
        np.testing.assert_allclose(cam.calibration_matrix(), K)
        g = gt[image.name]
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), g["R"], atol=1e-12)
        np.testing.assert_allclose(image.cam_from_world().translation, g["t"], atol=1e-12)
        np.testing.assert_allclose(g["K"], K)
        depth = g["depth"]()
        assert depth.shape == (SIZE[1], SIZE[0]) and depth.dtype == np.float32
        assert np.isfinite(depth).all() and depth.min() > 0.1  # the room encloses everything
        assert np.linalg.det(g["R"]) == pytest.approx(1.0)


def test_depth_lies_on_scene_surfaces():
    """Independent of the projection helpers: back-projected pixels lie on the box faces hit."""
    rng = np.random.default_rng(0)
    scene = build_scene(rng, "occluded", 96)
    ((R, t),) = camera_poses(rng, 1, scene)
    K = intrinsics(96, 72)
    _, depth = render_view(scene, K, R, t, 96, 72)
    cols, rows = np.meshgrid(np.arange(96), np.arange(72))
    uv = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], -1)
    X = unproject(uv, depth.ravel().astype(np.float64), K, R, t)
    lo, hi = scene.lo[None], scene.hi[None]  # (1, B, 3)
    inside = np.all((X[:, None] >= lo - 1e-4) & (X[:, None] <= hi + 1e-4), -1)
    on_face = np.any((np.abs(X[:, None] - lo) < 1e-4) | (np.abs(X[:, None] - hi) < 1e-4), -1)
    # Every point is on the boundary of some box (boxes other than the room: seen from outside).
    assert np.all(np.any(inside & on_face, -1))
    # and inside no other object box (that would mean a nearer surface was missed).
    strictly = np.all((X[:, None] > lo + 1e-3) & (X[:, None] < hi - 1e-3), -1)[:, 1:]
    assert not strictly.any()
    assert np.any(inside[:, 1:] & on_face[:, 1:])  # and some objects are in view


def test_depth_consistency_between_views(scene8):
    gt = load_ground_truth(scene8)
    a, b = gt["000.png"], gt["001.png"]
    da, db = a["depth"](), b["depth"]()
    rng = np.random.default_rng(1)
    kpts = rng.uniform(0, 1, (2000, 2)) * SIZE
    uv, vis = project_keypoints(kpts, da, a["K"], a["R"], a["t"], b["K"], b["R"], b["t"], db)
    assert vis.mean() > 0.5
    # Same 3D point from both sides: lift in a, then lift the projection in b.
    X_a = unproject(kpts[vis], sample_depth(da, kpts[vis]), a["K"], a["R"], a["t"])
    X_b = unproject(uv[vis], sample_depth(db, uv[vis]), b["K"], b["R"], b["t"])
    err = np.linalg.norm(X_a - X_b, axis=-1) / np.linalg.norm(X_a + b["R"].T @ b["t"], axis=-1)
    # Only points within a pixel of a depth edge in b may land on the other surface there.
    assert np.median(err) < 1e-5 and np.mean(err < 1e-4) > 0.95
    # And back: j -> i lands on the original keypoint.
    back, vis_back = project_keypoints(
        uv[vis], db, b["K"], b["R"], b["t"], a["K"], a["R"], a["t"], da
    )
    d = np.linalg.norm(back - kpts[vis], axis=-1)
    assert np.mean(vis_back) > 0.97 and np.median(d) < 0.05


def test_overlap_matrix(scene8):
    O = np.load(scene8 / "gt" / "overlap.npy")
    assert O.shape == (8, 8) and O.dtype == np.float32
    np.testing.assert_array_equal(np.diag(O), 1)
    assert O.min() >= 0 and O.max() <= 1
    for i in range(8):
        near = O[i, i + 1] if i < 7 else O[i, i - 1]
        far = O[i, 7] if i < 4 else O[i, 0]
        assert near > far
    assert O[0, 1] > 0.5
    # Against a direct recount: every pixel centre, nearest-pixel depth test.
    gt = load_ground_truth(scene8)
    names = sorted(gt)
    w, h = SIZE
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv = np.stack([cols.ravel(), rows.ravel()], -1)
    for i, j in [(0, 1), (1, 0), (0, 3), (5, 2)]:
        a, b = gt[names[i]], gt[names[j]]
        X = unproject(uv, a["depth"]().ravel().astype(np.float64), a["K"], a["R"], a["t"])
        p, z = project(X, b["K"], b["R"], b["t"])
        ok = (z > 0) & (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        col = np.clip(p[:, 0], 0, w - 1).astype(int)
        row = np.clip(p[:, 1], 0, h - 1).astype(int)
        ok &= np.abs(b["depth"]()[row, col] - z) < 0.02 * z
        assert abs(ok.mean() - O[i, j]) < 0.03, (i, j)


@pytest.mark.parametrize("preset", ["easy", "occluded", "repetitive"])
def test_presets_render(tmp_path, preset):
    out = synthesize(tmp_path, 2, seed=1, preset=preset, size=(96, 72))
    gt = load_ground_truth(out)
    assert sorted(gt) == ["000.png", "001.png"]
    import cv2

    img = cv2.imread(str(out / "images" / "000.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (72, 96, 3) and img.dtype == np.uint8
    assert img.std() > 20  # textured, not flat
    assert np.isfinite(np.load(out / "depth" / "001.npy")).all()


def test_repetitive_objects_share_texture():
    scene = build_scene(np.random.default_rng(0), "repetitive", 96)
    boxes = scene.hi[1:] - scene.lo[1:]
    cubes = np.flatnonzero(np.all(np.isclose(boxes, boxes[0]), -1)) + 1
    assert len(cubes) >= 8
    side = [6 * b + 1 for b in cubes]  # the +x face of each identical box
    assert len(set(scene.tex[side])) == 1
    assert np.ptp(scene.uv_offset[side], 0).max() == 0
    easy = build_scene(np.random.default_rng(0), "easy", 96)
    faces = [6 * b + f for b in range(len(easy.lo)) for f in (0, 1, 2, 3, 5)]
    assert len(set(easy.tex[faces])) == len(faces)  # distinct texture per visible face


@pytest.mark.skipif(not (DATASETS / "textures" / "misc").is_dir(), reason="no shared textures")
def test_photo_textures(tmp_path):
    out = synthesize(tmp_path, 2, seed=0, textures=DATASETS / "textures" / "misc", size=(96, 72))
    assert len(list((out / "images").glob("*.png"))) == 2
    (tmp_path / "empty").mkdir()
    with pytest.raises(GroupmatchError, match="No images"):
        synthesize(tmp_path / "x", 1, textures=tmp_path / "empty", size=(32, 24))


def _stereo(b=0.5, z=5.0, w=64, h=48):
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    I3 = np.eye(3)
    t_i, t_j = np.zeros(3), np.array([-b, 0.0, 0.0])  # camera j sits at x = +b
    return K, I3, t_i, t_j, np.full((h, w), z, np.float32), np.full((h, w), z, np.float32)


def test_project_keypoints_hand_made():
    K, I3, t_i, t_j, d_i, d_j = _stereo()
    shift = 50.0 * 0.5 / 5.0  # f * b / z = 5 px to the left
    kpts = np.array([[0.5, 0.5], [20.25, 10.75], [3.0, 30.0], [63.9, 47.9]])
    uv, vis = project_keypoints(kpts, d_i, K, I3, t_i, K, I3, t_j, d_j)
    np.testing.assert_allclose(uv, kpts - [shift, 0], atol=1e-9)
    np.testing.assert_array_equal(vis, [False, True, False, True])  # two fall off the left edge
    # Same camera: the top-left pixel centre maps to itself.
    uv, vis = project_keypoints(kpts[:1], d_i, K, I3, t_i, K, I3, t_i, d_i)
    np.testing.assert_allclose(uv, [[0.5, 0.5]])
    assert vis.all()
    # An occluder at depth 2 in j over the projection of the second point.
    occ = d_j.copy()
    occ[5:15, 10:20] = 2.0
    _, vis = project_keypoints(kpts, d_i, K, I3, t_i, K, I3, t_j, occ)
    np.testing.assert_array_equal(vis, [False, False, False, True])
    # uv project() round trip with unproject()
    X = unproject(kpts, np.full(4, 5.0), K, I3, t_i)
    np.testing.assert_allclose(project(X, K, I3, t_i)[0], kpts)


def test_true_matches_hand_made():
    K, I3, t_i, t_j, d_i, d_j = _stereo()
    kpts_i = np.array([[20.0, 10.0], [30.0, 20.0], [40.0, 30.0], [50.0, 40.0], [2.0, 2.0]])
    kpts_j = np.array(
        [
            [15.0 + 1.0, 10.0],  # 1 px from the true position: match with i0
            [25.0, 20.0 + 4.0],  # 4 px: between 3 and 5 px, ignored
            [35.0 + 20.0, 30.0],  # 20 px off: i2 and j2 unmatched
            [45.0, 40.0],  # exact but occluded in j
        ]
    )
    occ = d_j.copy()
    occ[37:43, 42:48] = 1.0
    matches, un_i, un_j = true_matches(kpts_i, kpts_j, d_i, K, I3, t_i, K, I3, t_j, occ)
    np.testing.assert_array_equal(matches, [[0, 0]])
    # i3 is occluded in j, i4 projects out of view; j3 sees the occluder (depth 1), which
    # projects to another place in i where i's depth is 5: not visible in i either.
    np.testing.assert_array_equal(un_i, [2, 3, 4])
    np.testing.assert_array_equal(un_j, [2, 3])
    m2, _, _ = true_matches(kpts_i, kpts_j, d_i, K, I3, t_i, K, I3, t_j, occ, match_px=5.0)
    np.testing.assert_array_equal(m2, [[0, 0], [1, 1]])


def test_bad_arguments(tmp_path):
    with pytest.raises(GroupmatchError, match="Unknown synthetic preset 'hard'"):
        synthesize(tmp_path, 2, preset="hard")
    with pytest.raises(GroupmatchError, match="num_images must be at least 1"):
        synthesize(tmp_path, 0)
    with pytest.raises(GroupmatchError, match="size must be"):
        synthesize(tmp_path, 1, size=(8, 8))
    with pytest.raises(GroupmatchError, match="No COLMAP text ground truth"):
        load_ground_truth(tmp_path)


@pytest.mark.skipif(not (DATASETS / "fountain-P11" / "gt").is_dir(), reason="no shared data")
def test_load_ground_truth_real_scene():
    gt = load_ground_truth(DATASETS / "fountain-P11")
    rec = pycolmap.Reconstruction(DATASETS / "fountain-P11" / "gt")
    assert len(gt) == rec.num_images() == 11
    for image in rec.images.values():
        g = gt[image.name]
        assert g["depth"] is None and (g["width"], g["height"]) == (1536, 1024)
        np.testing.assert_allclose(g["K"], rec.cameras[image.camera_id].calibration_matrix())
        np.testing.assert_allclose(g["R"], image.cam_from_world().rotation.matrix(), atol=1e-9)


def test_covisibility_from_counts_exact():
    from groupmatch.synthetic.geometry import covisibility_from_counts

    # 3 images of 100 samples; 0 sees 60 of 1's surface and 1 sees 40 of 0's; 2 sees nothing
    counts = np.array([[100, 40, 0], [60, 100, 0], [0, 0, 100]])
    seen = np.array([40, 80, 0])  # samples of each seen by some other image
    out = covisibility_from_counts(counts, seen)
    # shared (40 + 60) / 2 = 50 over min(40, 80) = 40: above 1, clipped
    np.testing.assert_allclose(out, [[1, 1, 0], [1, 1, 0], [0, 0, 1]])
    counts[1, 0] = 20  # now shared (40 + 20) / 2 = 30 over min(40, 80)
    np.testing.assert_allclose(covisibility_from_counts(counts, seen)[0, 1], 30 / 40)


def test_covisibility_file_agrees_with_pixel_overlap(scene8):
    O = np.load(scene8 / "gt" / "overlap.npy")
    C = np.load(scene8 / "gt" / "covisibility.npy")
    assert C.shape == (8, 8) and C.dtype == np.float32
    np.testing.assert_array_equal(C, C.T)
    np.testing.assert_array_equal(np.diag(C), 1)
    iu = np.triu_indices(8, 1)
    sym = (O + O.T)[iu] / 2
    # same samples, other denominator (samples some other view sees <= all): never smaller
    assert (C[iu] >= sym - 1e-6).all()
    assert np.corrcoef(C[iu], sym)[0, 1] > 0.9


def test_camera_spacing_and_rings():
    scene = build_scene(np.random.default_rng(0), "occluded", 64)
    default = camera_poses(np.random.default_rng(5), 12, scene)
    same = camera_poses(np.random.default_rng(5), 12, scene, None)
    for (r0, t0), (r1, t1) in zip(default, same, strict=True):
        np.testing.assert_array_equal(r0, r1)
        np.testing.assert_array_equal(t0, t1)

    def centres(poses):
        return np.array([-R.T @ t for R, t in poses])

    def azimuth_steps(c):
        return np.degrees(np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(c[:, 1], c[:, 0]))))))

    np.testing.assert_allclose(azimuth_steps(centres(default)), 10, atol=2.1)  # 10 +- 2 x 0.1
    wide = centres(camera_poses(np.random.default_rng(5), 24, scene, 25.0))
    # 14 views fit on a turn at 25 degrees: two rings, 1 m below and above, shifted by a half step
    np.testing.assert_allclose(azimuth_steps(wide[:14]), 25, atol=5.1)
    np.testing.assert_allclose(azimuth_steps(wide[14:]), 25, atol=5.1)
    assert wide[:14, 2].max() < 1.7 and wide[14:, 2].min() > 1.7
    with pytest.raises(GroupmatchError, match="spacing must be in"):
        synthesize(Path("unused"), 4, spacing=0)
