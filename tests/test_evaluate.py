import shutil

import numpy as np
import pycolmap
import pytest

from groupmatch.errors import GroupmatchError
from groupmatch.evaluate import evaluate, pose_auc, relative_pose_errors, rotation_angle_deg


def test_pose_auc_hand_computed():
    # SuperGlue's definition: the recall curve through (0, 0), (e_k, k/n), integrated by trapezoids
    # up to the threshold, errors at or above it cut the curve. Errors 0 and 10 deg:
    # AUC@5 and AUC@10 see recall 0.5 from 0 on -> 50%; AUC@20 = (7.5 [0..10] + 10 [10..20]) / 20
    auc5, auc10, auc20 = pose_auc([0.0, 10.0])
    assert auc5 == pytest.approx(50.0)
    assert auc10 == pytest.approx(50.0)
    assert auc20 == pytest.approx(87.5)
    assert pose_auc([np.inf, np.inf]) == [0.0, 0.0, 0.0]
    # a linear ramp of errors in [0, 5] gives about half the area at 5
    assert pose_auc(np.linspace(0, 5, 1001), (5.0,))[0] == pytest.approx(50.0, abs=0.2)


def test_relative_pose_errors_are_zero_for_gt_and_inf_for_missing():
    rng = np.random.default_rng(0)
    R, t = {}, {}
    for k in range(4):
        q = rng.normal(size=4)
        R[f"{k}"] = pycolmap.Rotation3d(q / np.linalg.norm(q)).matrix()
        t[f"{k}"] = rng.normal(size=3)
    errs = relative_pose_errors(R, t, R, t)
    np.testing.assert_allclose(errs, 0, atol=1e-4)
    R_est = {k: v for k, v in R.items() if k != "3"}
    errs = relative_pose_errors(R_est, t, R, t)
    assert np.isinf(errs).sum() == 3 and len(errs) == 6


def test_rotation_angle():
    R = pycolmap.Rotation3d(
        np.array([0, 0, np.sin(np.radians(15)), np.cos(np.radians(15))])
    ).matrix()
    assert rotation_angle_deg(R) == pytest.approx(30.0)


def _similar_copy(gt_dir, out_dir, drop=None):
    """The ground truth under a similarity transform (scale 3), optionally without one image."""
    rec = pycolmap.Reconstruction(str(gt_dir))
    q = np.array([0.1, 0.2, 0.3, 0.9])
    sim = pycolmap.Sim3d(3.0, pycolmap.Rotation3d(q / np.linalg.norm(q)), np.array([1.0, -2, 5]))
    rec.transform(sim)
    if drop is not None:
        rec.deregister_frame(rec.find_image_with_name(drop).frame_id)
    out_dir.mkdir()
    rec.write_text(str(out_dir))
    return out_dir


def _moved_copy(gt_dir, out_dir, move):
    """The ground truth with each frame's pose replaced: ``move(k, name, rotation, centre)``
    gives the new world-to-camera rotation and camera centre of the k-th frame."""
    rec = pycolmap.Reconstruction(str(gt_dir))
    for k, frame in enumerate(rec.frames.values()):
        pose = frame.rig_from_world
        name = rec.images[next(iter(frame.image_ids)).id].name
        centre = -(pose.rotation.inverse() * pose.translation)
        rotation, centre = move(k, name, pose.rotation, centre)
        frame.rig_from_world = pycolmap.Rigid3d(rotation, -(rotation * centre))
    out_dir.mkdir()
    rec.write_text(str(out_dir))
    return out_dir


def test_evaluate_is_invariant_to_similarity(fountain, tmp_path):
    model = _similar_copy(fountain / "gt", tmp_path / "model")
    m = evaluate(model, fountain / "gt")
    assert m["registered"] == m["total"] == 11
    assert m["rot_err_max_deg"] < 1e-3
    assert m["center_err_median"] < 1e-5
    assert m["auc5"] > 99.9


def test_evaluate_counts_missing_images_as_failures(fountain, tmp_path):
    model = _similar_copy(fountain / "gt", tmp_path / "model", drop="0005.jpg")
    m = evaluate(model, fountain / "gt")
    assert m["registered"] == 10 and m["total"] == 11
    # 10 of the 55 pairs involve the missing image
    assert m["auc5"] == pytest.approx(45 / 55 * 100, abs=0.1)


def test_evaluate_counts_images_placed_far_off(fountain, tmp_path):
    # three cameras turned half round about their own centre: 180 degrees off, the rest exact
    half_turn = pycolmap.Rotation3d(np.array([0.0, 1.0, 0.0, 0.0]))  # (x, y, z, w): about y
    turned = {"0002.jpg", "0005.jpg", "0008.jpg"}

    def move(k, name, rotation, centre):
        return (half_turn * rotation if name in turned else rotation), centre

    model = _moved_copy(fountain / "gt", tmp_path / "model", move)
    m = evaluate(model, fountain / "gt")
    assert m["rot_err_above_30deg"] == 3
    assert m["images_above_30deg"] == sorted(turned)
    assert m["rot_err_max_deg"] == pytest.approx(180.0, abs=1e-3)
    assert m["rot_err_median_deg"] < 1e-3
    exact = evaluate(fountain / "gt", fountain / "gt")
    assert exact["rot_err_above_30deg"] == 0 and exact["images_above_30deg"] == []


def test_evaluate_gives_the_same_numbers_on_every_call(fountain, tmp_path):
    # noisy centres (every third image far off) make the alignment's RANSAC matter: before its
    # seed was set, consecutive calls in one process gave a median of 7.9 or 17.2 degrees
    rng = np.random.default_rng(0)

    def move(k, name, rotation, centre):
        noise = rng.normal(scale=0.3 if k % 3 else 2.0, size=3)
        q = rng.normal(size=4) * 0.02 + np.array([0, 0, 0, 1.0])
        return pycolmap.Rotation3d(q / np.linalg.norm(q)) * rotation, centre + noise

    model = _moved_copy(fountain / "gt", tmp_path / "model", move)

    def numbers():  # nan (no 3D points here) is not equal to itself
        return {k: v for k, v in evaluate(model, fountain / "gt").items() if v == v}

    first = numbers()
    assert first["rot_err_median_deg"] > 1
    for _ in range(3):
        assert numbers() == first


def test_evaluate_bad_paths(tmp_path, fountain):
    with pytest.raises(GroupmatchError, match="is not a folder"):
        evaluate(tmp_path / "nope", fountain / "gt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(GroupmatchError, match="is not a COLMAP model"):
        evaluate(tmp_path / "empty", fountain / "gt")
    shutil.copytree(fountain / "gt", tmp_path / "gt")
    (tmp_path / "gt" / "images.txt").write_text("garbage\n")
    with pytest.raises(GroupmatchError, match="is not a COLMAP model"):
        evaluate(fountain / "gt", tmp_path / "gt")
