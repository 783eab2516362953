"""Reference geometry from known cameras, sparse labels from it, and the real-group source."""

from __future__ import annotations

import shutil

import numpy as np
import pycolmap
import pytest
import torch

from groupmatch.errors import GroupmatchError
from groupmatch.features import extract
from groupmatch.io import read_features
from groupmatch.reference import (
    add_triangulated,
    dlt,
    epipolar_distance,
    gt_reference,
    read_reference,
    reference_covisibility,
    triangulate_tracks,
    view_pairs,
    wide_baseline_subset,
    write_reference,
)
from groupmatch.synthetic import synthesize
from groupmatch.synthetic.geometry import load_ground_truth, true_matches_from_gt
from groupmatch.training.real import scene_views, sparse_labels, transfer_stretch


def _look_at(centre, target=(0.0, 0.0, 0.0)):
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def _ring(n=4, radius=5.0, step_deg=15.0):
    poses = [
        _look_at(radius * np.array([np.sin(a), 0.0, -np.cos(a)]))
        for a in np.radians(step_deg * np.arange(n))
    ]
    R, t = (np.stack(x) for x in zip(*poses, strict=True))
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    return [cam] * n, R, t


def _pixels(cam, R, t, X):
    return cam.img_from_cam(X @ R.T + t)


def test_dlt_and_triangulation_recover_points_and_drop_a_bad_observation():
    cams, R, t = _ring()
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (5, 3))
    obs_image = np.repeat(np.arange(4), 5)
    obs_xy = np.concatenate([_pixels(cams[i], R[i], t[i], X) for i in range(4)])
    tracks = [np.arange(p, 20, 5) for p in range(5)]  # point p in every image
    P = np.concatenate([R, t[:, :, None]], 2)
    xn = np.stack([cams[0].cam_from_img(obs_xy[tr]) for tr in tracks])
    np.testing.assert_allclose(dlt(xn, P[None].repeat(5, 0)), X, atol=1e-9)
    # point 0 is 6 px off in image 2: that observation goes, the rest triangulate exactly
    obs_xy[10] += [6.0, 0.0]
    pts, kept, err, ang = triangulate_tracks(tracks, obs_image, obs_xy, cams, R, t, 1.0, 3, 2.0)
    assert len(pts) == 5 and sorted(len(k) for k in kept) == [3, 4, 4, 4, 4]
    short = [k for k in kept if len(k) == 3][0]
    assert 10 not in short
    np.testing.assert_allclose(np.sort(pts, 0), np.sort(X, 0), atol=1e-6)
    assert err.max() < 1e-6 and ang.min() > 25  # rays 15 degrees apart, 3+ views
    # the angle test: cameras 0.5 degrees apart give no point
    cams_n, R_n, t_n = _ring(step_deg=0.5)
    xy_n = np.concatenate([_pixels(cams_n[i], R_n[i], t_n[i], X) for i in range(4)])
    assert len(triangulate_tracks(tracks, obs_image, xy_n, cams_n, R_n, t_n, 1.0, 3, 2.0)[0]) == 0


def test_epipolar_distance_and_view_pairs():
    cams, R, t = _ring(n=6, step_deg=20.0)
    X = np.array([[0.2, -0.1, 0.3]])
    x0 = cams[0].cam_from_img(_pixels(cams[0], R[0], t[0], X))
    x1 = cams[1].cam_from_img(_pixels(cams[1], R[1], t[1], X) + [0.0, 4.0])
    R01, t01 = R[1] @ R[0].T, t[1] - R[1] @ R[0].T @ t[0]
    d = epipolar_distance(x0, x1, R01, t01, 500.0, 500.0)
    assert 1.0 < d[0] < 4.0  # 4 px off across a near-horizontal epipolar line
    x1_true = cams[1].cam_from_img(_pixels(cams[1], R[1], t[1], X))
    assert epipolar_distance(x0, x1_true, R01, t01, 500.0, 500.0)[0] < 1e-9
    # each view with its 2 nearest views under 45 degrees: neighbours on the ring
    assert view_pairs(R, 2, 45.0) == [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4), (3, 5), (4, 5)]
    assert view_pairs(R, 3, 15.0) == []  # every neighbour is 20 degrees away


def test_wide_baseline_subset_keeps_neighbours_20_to_40_degrees_apart():
    _, R, _ = _ring(n=25, step_deg=7.5)  # 0, 7.5, ..., 180 degrees
    pick = wide_baseline_subset(R, 20.0, 40.0, 16)
    assert pick == [0, 3, 6, 9, 12, 15, 18, 21, 24]  # 22.5 degrees apart
    assert wide_baseline_subset(R, 20.0, 40.0, 4, min_views=4) == [0, 3, 6, 9]
    # 90 degrees of views: 5 at 22.5 degrees; down to 10 degrees apart the most is 7 (15 apart)
    assert wide_baseline_subset(R[:13], 20.0, 40.0, 16) == [0, 2, 4, 6, 8, 10, 12]
    _, R2, _ = _ring(n=3, step_deg=50.0)  # neighbours too far apart: view 0 alone
    assert wide_baseline_subset(R2, 20.0, 40.0, 16) == [0]


def test_transfer_stretch_of_affine_maps():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 100, (50, 2))
    q = np.array([[50.0, 50.0], [500.0, 500.0]])
    iso = transfer_stretch(src, 2.0 * src + 7, q)
    aniso = transfer_stretch(src, src * [3.0, 1.0], q)
    assert iso[0] == pytest.approx(1.0) and aniso[0] == pytest.approx(3.0)
    assert np.isinf(iso[1])  # no point within the radius


@pytest.fixture(scope="module")
def labelled_scene(tmp_path_factory, one_thread):
    """A synthetic scene (depth maps exist) with SIFT and DISK features and its reference
    geometry from the true cameras, as a real scene gets it. Seed 21 was not used to choose
    the thresholds."""
    scene = tmp_path_factory.mktemp("real") / "synth-easy"
    synthesize(scene, 8, 21, "easy", None, (640, 480))
    names = sorted(p.name for p in (scene / "images").glob("*.png"))
    extract(scene / "images", scene / "sift.h5", {"type": "sift", "resize_max": None}, names,
            progress=False)  # fmt: skip
    disk = {"type": "disk", "max_keypoints": 1024, "resize_max": None}
    extract(scene / "images", scene / "disk.h5", disk, names, progress=False)
    gt_reference(scene, scene)
    return scene


def _depth_errors(scene, ref, points=None) -> np.ndarray:
    """Relative depth error of each observation of the reference's points (those with index in
    ``points``, a slice, when given) against the scene's depth maps."""
    from groupmatch.synthetic.geometry import sample_depth

    gt = load_ground_truth(scene)
    keep = np.ones(len(ref["obs_point"]), bool)
    if points is not None:
        keep = (ref["obs_point"] >= points.start) & (ref["obs_point"] < points.stop)
    errors = []
    for i, name in enumerate(ref["names"]):
        sel = keep & (ref["obs_image"] == i)
        X = ref["points3D"][ref["obs_point"][sel]]
        z = X @ gt[name]["R"][2] + gt[name]["t"][2]
        true = sample_depth(gt[name]["depth"](), ref["obs_xy"][sel].astype(np.float64))
        ok = np.isfinite(true)
        errors.append(np.abs(z[ok] / true[ok] - 1))
    return np.concatenate(errors)


def test_reference_points_agree_with_the_depth_maps(labelled_scene):
    ref = read_reference(labelled_scene / "reference.h5")
    assert ref["source"] == "gt" and ref["stats"]["disk"]["points"] > 500
    assert ref["stats"]["sift"]["points"] > 500
    errors = _depth_errors(labelled_scene, ref)
    assert np.median(errors) < 0.005 and np.mean(errors < 0.02) > 0.95
    O = reference_covisibility(ref)
    assert np.allclose(O, O.T) and np.all(np.diag(O) == 1) and 0 < O[0, 1] < 1


def test_a_colmap_reference_gets_points_of_other_features(labelled_scene, tmp_path):
    """A COLMAP-like reference (the scene's SIFT points, image 3 unregistered) of a scene
    without gt/ gets DISK points triangulated with its registered cameras held fixed, once, when
    its data.real.colmap settings ask; the labels made before are dropped."""
    from groupmatch.training.config import default_real
    from groupmatch.training.real import build_reference

    ref = read_reference(labelled_scene / "reference.h5")
    sift = ref["stats"]["sift"]["points"]  # the SIFT points come first
    obs = ref["obs_point"] < sift
    registered = np.arange(len(ref["names"])) != 3
    obs &= registered[ref["obs_image"]]
    (tmp_path / "datasets" / "s").mkdir(parents=True)
    (tmp_path / "datasets" / "s" / "images").symlink_to(labelled_scene / "images")  # no gt/
    cache = tmp_path / "cache" / "s"
    cache.mkdir(parents=True)
    path = cache / "reference.h5"
    write_reference(
        path, "colmap", ref["names"], ref["cameras"], ref["R"], ref["t"], registered,
        ref["points3D"][:sift], ref["error"][:sift], ref["angle"][:sift], ref["obs_image"][obs],
        ref["obs_point"][obs], ref["obs_xy"][obs], {"points": sift},
    )  # fmt: skip
    shutil.copy(labelled_scene / "disk.h5", cache / "disk.h5")
    for old in ("groups.pt", "groups.partial.pt"):
        (cache / old).write_bytes(b"labels of the reference before")
    rconf = {
        **default_real,
        "datasets": str(tmp_path / "datasets"),
        "cache": str(tmp_path / "cache"),
        "colmap": {"s": {"triangulate": ["disk"]}},
    }
    assert build_reference("s", rconf) == path
    assert not (cache / "groups.pt").exists() and not (cache / "groups.partial.pt").exists()
    dense = read_reference(path)
    added = dense["stats"]["triangulated"]["disk"]["points"]
    assert added > 500 and len(dense["points3D"]) == sift + added
    assert np.array_equal(dense["points3D"][:sift], ref["points3D"][:sift])
    n_obs = int(obs.sum())
    assert np.array_equal(dense["obs_point"][:n_obs], ref["obs_point"][obs])
    assert not (dense["obs_image"][n_obs:] == 3).any()  # not from the unregistered image
    assert set(np.unique(dense["obs_point"][n_obs:])) == set(range(sift, sift + added))
    errors = _depth_errors(labelled_scene, dense, slice(sift, sift + added))
    assert np.median(errors) < 0.005 and np.mean(errors < 0.02) > 0.95
    assert add_triangulated(path, cache, ["disk"]) == []  # there already


def test_sparse_labels_agree_with_depth_labels(labelled_scene):
    """The item of the training issue: positives precise to 0.98 against depth labels."""
    ref = read_reference(labelled_scene / "reference.h5")
    gt = load_ground_truth(labelled_scene)
    names = ref["names"]
    feats = [read_features(labelled_scene / "disk.h5", n) for n in names]
    views = scene_views(ref, [f["keypoints"] for f in feats], 2.0, 1.5)
    positives = correct = dense = negatives = wrong_negatives = 0
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            m, ua, ub = sparse_labels(views[i], views[j])
            kp_i, kp_j = feats[i]["keypoints"], feats[j]["keypoints"]
            dm, _, _ = true_matches_from_gt(gt, names[i], names[j], kp_i, kp_j)
            true = {tuple(x) for x in dm}
            positives += len(m)
            correct += sum(tuple(x) in true for x in m)
            dense += len(dm)
            negatives += len(ua) + len(ub)
            wrong_negatives += np.isin(ua, dm[:, 0]).sum() + np.isin(ub, dm[:, 1]).sum()
    precision, recall = correct / positives, correct / dense
    print(
        f"sparse labels: precision {precision:.4f}, recall {recall:.3f} of {dense} depth "
        f"matches; {negatives} unmatched, {wrong_negatives} of them matched by depth"
    )
    assert precision >= 0.98
    assert recall > 0.5
    assert wrong_negatives <= 0.01 * negatives and negatives > 1000


def test_occlusion_rule_labels_hidden_points_unmatched(labelled_scene):
    """Keypoints whose point lies behind the surface the other view sees: unmatched, and
    hidden there by the depth maps (the depth maps' visibility is the truth)."""
    from groupmatch.synthetic.geometry import project_keypoints_from_gt

    ref = read_reference(labelled_scene / "reference.h5")
    gt = load_ground_truth(labelled_scene)
    names = ref["names"]
    feats = [read_features(labelled_scene / "disk.h5", n) for n in names]
    views = scene_views(ref, [f["keypoints"] for f in feats], 2.0, 1.5)
    added = visible = 0
    for i, j in [(i, j) for i in range(len(names)) for j in range(len(names)) if i != j]:
        m0, u0, _ = sparse_labels(views[i], views[j])
        m1, u1, _ = sparse_labels(views[i], views[j], occlusion_ratio=1.25)
        new = np.setdiff1d(u1, u0)
        assert not np.isin(new, m1[:, 0]).any() and len(m1) <= len(m0)
        _, seen = project_keypoints_from_gt(gt, names[i], names[j], feats[i]["keypoints"][new])
        added, visible = added + len(new), visible + int(seen.sum())
    print(f"occlusion rule: {added} more unmatched, {visible} of them visible by depth")
    assert added > 500 and visible <= 0.01 * added


def test_real_source_builds_groups_in_the_record_layout(labelled_scene, tmp_path):
    from groupmatch.training.batching import group_batch, load_scene
    from groupmatch.training.metrics import evaluate_groups
    from groupmatch.training.real import build_split

    datasets, cache = tmp_path / "datasets", tmp_path / "cache"
    (datasets / "s").mkdir(parents=True)
    for sub in ("images", "gt"):
        (datasets / "s" / sub).symlink_to(labelled_scene / sub)
    # the scene's features and reference are reused: build_split computes only the labels
    (cache / "s").mkdir(parents=True)
    for f in ("disk.h5", "sift.h5", "reference.h5"):
        shutil.copy(labelled_scene / f, cache / "s" / f)
    conf = {
        "num_sources": [2, 2],
        "overlap": [0.1, 0.7],
        "real": {
            "datasets": str(datasets),
            "cache": str(cache),
            "train_scenes": ["s"],
            "val_scenes": [],
            "features": {"type": "disk", "max_keypoints": 1024, "resize_max": None},
        },
    }
    (path,) = build_split(conf, "train", progress=False)
    scene = load_scene(path)
    assert scene["kind"] == "real" and scene["groups"]
    assert not (cache / "s" / "groups.partial.pt").exists()  # removed once the cache is saved
    assert [c["model"] for c in scene["cameras"]] == ["PINHOLE"] * 8
    ref = read_reference(cache / "s" / "reference.h5")
    O = reference_covisibility(ref)
    for g in scene["groups"]:
        assert len(g["sources"]) == 2 and g["target"] not in g["sources"]
        assert all(0.1 <= O[g["target"], s] <= 0.7 for s in g["sources"])
        assert (g["labels0"][0] >= 0).sum() > 10 and (g["labels0"][0] == -1).sum() > 10
    batch = group_batch(scene, scene["groups"][0], 256)
    assert batch["labels0"].shape[0] == 2 and batch["keypoints_s"].shape[1] <= 256

    # the metrics read the per-image cameras: the labelled matches give poses near the truth
    def oracle(data):
        return data["labels0"].clamp(min=-1)

    metrics = evaluate_groups(oracle, [scene], max_groups=2)
    assert metrics["precision"] == 100.0 and metrics["auc@5"] > 50
    with pytest.raises(Exception, match="val_scenes is empty"):
        build_split(conf, "val", progress=False)
    # a misspelt scene of either split is named before any scene is built (the train split's
    # first scene too), and so is a datasets folder that is not there
    typo = {**conf, "real": {**conf["real"], "train_scenes": ["s", "t"], "val_scenes": ["u"]}}
    with pytest.raises(GroupmatchError) as err:
        build_split(typo, "val", progress=False)
    assert str(err.value) == (
        f"data.real.train_scenes: {datasets} has no scene t (a folder with images/; it has s)"
    )
    typo["real"]["datasets"] = str(tmp_path / "nothing")
    with pytest.raises(GroupmatchError, match="data.real.datasets: .*nothing is not a folder"):
        build_split(typo, "train", progress=False)

    # other label settings label the scene again: the occlusion rule and look-alike groups
    # (here the least co-visible pairs, as the synthetic ring has no look-alikes; the
    # pipeline matches every pair of 8 images)
    mutual = np.minimum(O, O.T)[~np.eye(len(O), dtype=bool)]
    far = float(np.sort(mutual)[2])
    more = {"occlusion_ratio": 1.25, "lookalikes": 3, "lookalike_max_covisibility": far}
    conf2 = {**conf, "real": {**conf["real"], **more}}
    (path,) = build_split(conf2, "train", progress=False)
    relabelled = load_scene(path)
    assert relabelled["settings"]["occlusion_ratio"] == 1.25
    flagged = [(g["target"], s) for g in relabelled["groups"]
               for s, f in zip(g["sources"], g["lookalike"], strict=True) if f]  # fmt: skip
    assert 1 <= len(flagged) and all(O[t, s] <= far for t, s in flagged)
    lookalike = [g for g in relabelled["groups"] if any(g["lookalike"])]
    assert 1 <= len(lookalike) <= 3
    assert len(relabelled["groups"]) == len(scene["groups"]) + len(lookalike)
    assert (cache / "s" / "overlap" / "pairs.txt").is_file()  # the pipeline's own stage
    metrics = evaluate_groups(oracle, [relabelled])
    assert metrics["lookalike_pairs"] == len(flagged)
    assert metrics["pairs"] == sum(len(g["sources"]) for g in relabelled["groups"]) - len(flagged)
    stamp = path.stat().st_mtime_ns
    build_split(conf2, "train", progress=False)  # the same settings: kept
    assert path.stat().st_mtime_ns == stamp
    # a cache from before caches kept their settings is kept while the new rules are off
    old = torch.load(path, weights_only=True)
    del old["settings"]
    torch.save(old, path)
    stamp = path.stat().st_mtime_ns
    build_split(conf, "train", progress=False)
    assert path.stat().st_mtime_ns == stamp


def test_cap_groups_keeps_small_lists_and_draws_large_ones_in_order():
    from groupmatch.training.real import cap_groups

    groups = [(t, [t + 1, t + 2]) for t in range(10)]
    rng = np.random.default_rng(0)
    assert cap_groups(groups, None, rng) is groups and cap_groups(groups, 10, rng) is groups
    kept = cap_groups(groups, 4, rng)
    assert len(kept) == 4 and len(set(g[0] for g in kept)) == 4
    assert [g[0] for g in kept] == sorted(g[0] for g in kept)


def test_inference_tracks_match_each_source_pair_once(monkeypatch):
    """Groups sharing source pairs reuse their matches: same tracks, fewer matcher calls."""
    import groupmatch.matching as matching
    from groupmatch.training.records import inference_tracks

    calls = []

    class Counting:
        def __init__(self, conf, device):
            pass

        def __call__(self, batch):
            calls.extend((int(a["id"]), int(b["id"])) for a, b in batch)
            return [(np.arange(len(a["keypoints"])), np.ones(len(a["keypoints"]), np.float32))
                    for a, b in batch]  # fmt: skip

    monkeypatch.setattr(matching, "LightGlueMatcher", Counting)
    rng = np.random.default_rng(1)
    kp = rng.uniform(0, 200, (60, 2))
    feats = [{"id": k, "keypoints": kp + k, "image_size": np.array([256, 256])} for k in range(4)]
    cams = [pycolmap.Camera(model="SIMPLE_PINHOLE", width=256, height=256,
                            params=[300, 128, 128]) for _ in feats]  # fmt: skip
    tracks = inference_tracks(feats, cams)
    first = tracks([0, 1, 2])
    assert sorted(calls) == [(0, 1), (0, 2), (1, 2)]
    again = tracks([1, 2, 3])
    assert sorted(calls[3:]) == [(1, 3), (2, 3)]  # (1, 2) not matched again
    assert all((x >= 0).sum() > 30 for x in first)  # pure translations: verified, tracked
    fresh = inference_tracks(feats, cams)([1, 2, 3])
    assert all(np.array_equal(a, b) for a, b in zip(again, fresh, strict=True))


def test_label_groups_resume_after_an_interruption(tmp_path):
    """A labelling run killed part-way goes on from its last kept group, with the records an
    uninterrupted run gives; other groups or settings start over."""
    from groupmatch.training.real import label_groups

    groups = [(t, [t + 1, t + 2]) for t in range(7)]
    calls = []

    def label(t, s):
        calls.append(t)
        if len(calls) == 6 and stop:
            raise KeyboardInterrupt
        return {"target": t, "labels0": [torch.full((3,), t + s[0])]}

    partial, settings = tmp_path / "groups.partial.pt", {"match_px": 3.0, "features": {"a": None}}
    stop = True
    with pytest.raises(KeyboardInterrupt):
        label_groups(groups, label, partial, settings, every=2)
    assert partial.is_file() and calls == [0, 1, 2, 3, 4, 5]
    stop, calls[:] = False, []
    resumed = label_groups(groups, label, partial, settings, every=2)
    assert calls == [4, 5, 6]  # groups 0-3 were kept, 4 was lost with the interruption
    calls[:] = []
    fresh = label_groups(groups, label, tmp_path / "none.pt", settings, every=2)
    assert [r["target"] for r in resumed] == list(range(7))
    pairs = zip(resumed, fresh, strict=True)
    assert all(torch.equal(a["labels0"][0], b["labels0"][0]) for a, b in pairs)
    calls[:] = []
    label_groups(groups, label, partial, {**settings, "match_px": 2.0}, every=2)
    assert calls == list(range(7))  # other settings: not resumed
    calls[:] = []
    label_groups(groups[:6] + [(9, [1, 2])], label, partial, settings, every=2)
    assert calls == [0, 1, 2, 3, 4, 5, 9]  # other groups: not resumed
