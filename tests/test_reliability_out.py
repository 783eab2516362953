"""OUT under stress: two runs at once, a full disk, a damaged database."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import groupmatch
from groupmatch.io import LOCK, output_lock, pair_contexts, read_matches
from groupmatch_cli.main import main

pytestmark = pytest.mark.slow

FAST = ["--features", "sift", "--matcher", "nn", "--max-keypoints", "1024"]


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def six_images(tmp_path_factory):
    scene = groupmatch.synthesize(
        tmp_path_factory.mktemp("out") / "scene", num_images=6, seed=5, size=(320, 240)
    )
    return scene / "images"


def _registered(out):
    return json.loads((out / "summary.json").read_text())["registered"]


def test_a_second_run_on_the_same_out_is_refused_and_touches_nothing(six_images, tmp_path):
    out = tmp_path / "out"
    with output_lock(out):
        result = cli("reconstruct", six_images, out, *FAST)
        assert result.exit_code == 2
        lines = result.output.strip().splitlines()
        assert lines == [
            f"error: {out} is in use by another groupmatch run (pid {os.getpid()}): wait for it "
            "to end, or choose another output folder"
        ]
        assert sorted(p.name for p in out.iterdir()) == [LOCK]  # nothing written
        assert cli("extract", six_images, out, *FAST[:2]).exit_code == 2
    result = cli("reconstruct", six_images, out, *FAST)
    assert result.exit_code == 0, result.output
    assert _registered(out) == 6


def test_a_lock_left_by_a_killed_run_blocks_no_one(six_images, tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from groupmatch.io import output_lock\n"
            "with output_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)",
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    assert cli("reconstruct", six_images, out, *FAST).exit_code == 2  # while it lives
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert (out / LOCK).read_text().strip() == str(holder.pid)  # the file stays behind
    result = cli("reconstruct", six_images, out, *FAST)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "error",
    [
        OSError(errno.ENOSPC, "No space left on device"),
        # h5py's: errno only in the message
        OSError(
            "Can't write data (file write failed: time = Fri Dec 18, filename = 'x', "
            "file descriptor = 5, errno = 28, error message = 'No space left on device')"
        ),
    ],  # fmt: skip
    ids=["errno", "h5py"],
)
def test_a_full_disk_is_one_line_and_the_rerun_resumes(six_images, tmp_path, monkeypatch, error):
    import groupmatch.features as features

    out = tmp_path / "out"
    write = features.write_features
    calls = []

    def full_after_two(fd, name, value):
        calls.append(name)
        if len(calls) > 2:
            raise error
        write(fd, name, value)

    monkeypatch.setattr(features, "write_features", full_after_two)
    monkeypatch.setattr(features, "CHUNK", 2)  # two images per commit of features.h5
    result = cli("reconstruct", six_images, out, *FAST)
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        f"error: cannot write {out / 'features.h5'}: No space left on device: free some space "
        "or choose another folder, then rerun the same command (the work finished so far is kept)"
    )
    assert "Traceback" not in result.output
    assert not list(out.glob("*.tmp"))
    assert len(groupmatch.io.list_feature_names(out / "features.h5")) == 2  # the first commit
    monkeypatch.setattr(features, "write_features", write)  # space freed
    result = cli("reconstruct", six_images, out, *FAST)
    assert result.exit_code == 0, result.output
    assert "2 of 6 images already in features.h5, extracting 4" in result.output
    assert _registered(out) == 6


def test_a_damaged_database_is_rebuilt(six_images, tmp_path):
    out = tmp_path / "out"
    assert cli("reconstruct", six_images, out, *FAST).exit_code == 0
    before = json.loads((out / "summary.json").read_text())
    (out / "database.db").write_bytes(os.urandom(4096))
    result = cli("reconstruct", six_images, out, *FAST, "--mapper", "global")
    assert result.exit_code == 0, result.output
    assert "database.db cannot be read (damaged?): rebuilt from matches.h5 and features.h5" in (
        result.output
    )
    assert _registered(out) == before["registered"] == 6
    names = sorted(p.name for p in six_images.iterdir())
    assert groupmatch.colmap_db.database_ok(out / "database.db", names)


def _run(images, out, settings, monkeypatch=None):
    """reconstruct through the API; returns the summary and the pairs a pairwise matcher
    matched in this run."""
    import groupmatch.matching as matching

    matched = []
    batch = matching._match_batch

    def counting(matcher, pairs):
        matched.extend(pairs)
        return batch(matcher, pairs)

    if monkeypatch is not None:
        monkeypatch.setattr(matching, "_match_batch", counting)
    config = groupmatch.load_config(None, settings)
    summary = groupmatch.reconstruct(images, out, config, progress=False)
    if monkeypatch is not None:
        monkeypatch.setattr(matching, "_match_batch", batch)
    return summary, len(matched)


NN = {"features": {"type": "sift", "max_keypoints": 1024}, "matcher": {"type": "nn"}}


def test_photos_removed_replaced_added_between_runs(six_images, tmp_path, monkeypatch):
    import cv2

    photos = tmp_path / "photos"
    shutil.copytree(six_images, photos)
    out = tmp_path / "out"
    first, _ = _run(photos, out, NN)
    assert first["registered"] == 6 and "changes" not in first

    def fresh(tag):
        return _run(photos, tmp_path / f"fresh_{tag}", NN)[0]

    # removed: its pairs and nothing else go; no pair is matched again
    (photos / "002.png").unlink()
    summary, matched = _run(photos, out, NN, monkeypatch)
    assert summary["changes"] == {"removed": ["002.png"], "replaced": [], "added": []}
    assert matched == 0 and summary["pairs"] == 10
    assert "002.png" not in groupmatch.io.list_feature_names(out / "features.h5")
    same = fresh("removed")
    assert summary["registered"] == same["registered"] == 5
    assert abs(summary["num_points3D"] - same["num_points3D"]) <= 0.01 * same["num_points3D"]
    # replaced (same name, other content): its features and its 4 pairs are redone
    blurred = cv2.GaussianBlur(cv2.imread(str(photos / "004.png")), (0, 0), 1.5)
    cv2.imwrite(str(photos / "004.png"), blurred)
    summary, matched = _run(photos, out, NN, monkeypatch)
    assert summary["changes"] == {"removed": [], "replaced": ["004.png"], "added": []}
    assert matched == 4
    same = fresh("replaced")
    assert summary["registered"] == same["registered"]
    assert abs(summary["num_points3D"] - same["num_points3D"]) <= 0.01 * same["num_points3D"]
    # added back: its 5 pairs only
    shutil.copy(six_images / "002.png", photos / "002.png")
    summary, matched = _run(photos, out, NN, monkeypatch)
    assert summary["changes"] == {"removed": [], "replaced": [], "added": ["002.png"]}
    assert matched == 5 and summary["pairs"] == 15
    same = fresh("added")
    assert summary["registered"] == same["registered"] == 6
    assert abs(summary["num_points3D"] - same["num_points3D"]) <= 0.01 * same["num_points3D"]
    # touched, not changed: nothing is redone, and the line says nothing changed
    os.utime(photos / "001.png")
    result = cli("reconstruct", photos, out, *FAST)
    assert result.exit_code == 0 and "since the last run" not in result.output
    # ... nor when a later stage is (the features file restamps the photo, its features stay,
    # so the overlap stage keeps its files)
    kept = {name: (out / name).stat().st_mtime_ns for name in ("overlap.npy", "matches.h5")}
    os.utime(photos / "003.png")
    result = cli("reconstruct", photos, out, *FAST, "--mapper", "global")
    assert result.exit_code == 0 and "since the last run" not in result.output
    assert {name: (out / name).stat().st_mtime_ns for name in kept} == kept


def _same_matches(out, fresh) -> None:
    """Every pair of a fresh run's matches.h5 is in ``out``'s, matched in the same context to
    the same matches."""
    rerun, first = pair_contexts(out / "matches.h5"), pair_contexts(fresh / "matches.h5")
    assert all(rerun[k] == c for k, c in first.items())
    for key in first:
        a, b = key.split("/")
        m_rerun, m_fresh = (read_matches(d / "matches.h5", a, b)[0] for d in (out, fresh))
        assert np.array_equal(m_rerun, m_fresh), key


def test_photos_removed_replaced_and_added_in_a_groupwise_run(tmp_path):
    """CoMatcher (the default): groups without a changed photo keep their tracks, and their
    passes against unchanged targets are not run again; the model is a fresh run's."""
    import cv2

    scene = groupmatch.synthesize(tmp_path / "scene", num_images=12, seed=5, size=(320, 240))
    photos = scene / "images"
    settings = {"features": {"type": "disk", "max_keypoints": 256}}
    first, _ = _run(photos, tmp_path / "out", settings)
    assert first["groups"] == 3 and first["groups_connected"] == 3
    assert first["passes_run"] == first["passes"] > 6
    shutil.move(photos / "011.png", tmp_path / "011.png")
    blurred = cv2.GaussianBlur(cv2.imread(str(photos / "009.png")), (0, 0), 1.0)
    cv2.imwrite(str(photos / "009.png"), blurred)  # in the group of 011
    result = cli("reconstruct", photos, tmp_path / "out", "--max-keypoints", 256)
    assert result.exit_code == 0, result.output
    assert result.output.strip().endswith("1 image removed, 1 replaced since the last run")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    same, _ = _run(photos, tmp_path / "fresh", settings)
    assert summary["groups"] == same["groups"] == 3
    # the group of 011 and 009 is connected again, the other two are kept, and so are their
    # passes against each other
    assert summary["groups_connected"] == 1 and same["groups_connected"] == 3
    assert summary["passes"] == same["passes"] and summary["passes_run"] < summary["passes"]
    _same_matches(tmp_path / "out", tmp_path / "fresh")  # kept or not, as a fresh run
    assert summary["registered"] == same["registered"] == 11
    assert abs(summary["num_points3D"] - same["num_points3D"]) <= 0.01 * same["num_points3D"]
    # added back: its group is connected again, and the model is a fresh run's
    shutil.move(tmp_path / "011.png", photos / "011.png")
    summary, _ = _run(photos, tmp_path / "out", settings)
    assert summary["changes"] == {"removed": [], "replaced": [], "added": ["011.png"]}
    same, _ = _run(photos, tmp_path / "fresh_added", settings)
    assert summary["groups_connected"] < same["groups_connected"] == summary["groups"]
    _same_matches(tmp_path / "out", tmp_path / "fresh_added")
    assert summary["registered"] == same["registered"] == 12
    assert abs(summary["num_points3D"] - same["num_points3D"]) <= 0.01 * same["num_points3D"]


def _write_views(folder, views):
    import cv2

    folder.mkdir()
    for k, view in enumerate(views):
        cv2.imwrite(str(folder / f"{k}.png"), view)
    return folder


def _texture(seed, shape=(240, 360, 3)):
    import cv2

    noise = np.random.default_rng(seed).random(shape) * 255
    return cv2.GaussianBlur(noise.astype(np.uint8), (0, 0), 2)


@pytest.mark.parametrize("kind", ["turned", "apart"])
def test_no_model_says_why_and_a_rerun_fails_again(tmp_path, kind):
    """Photos turned about the optical axis (one spot: no baseline) verify every pair but
    start no model; photos of nothing in common verify none. Either way exit 1 with the
    reason, and so does a rerun on the same OUT, which finds the stored run (it once exited 0
    in silence)."""
    if kind == "turned":
        import cv2

        photo = _texture(0, (400, 400, 3))
        turned = [
            cv2.warpAffine(photo, cv2.getRotationMatrix2D((200, 200), 6 * k, 1), (400, 400))
            for k in range(4)
        ]
        views = [v[80:320, 40:360] for v in turned]
    else:
        views = [_texture(seed, (240, 320, 3)) for seed in range(4)]
    images, out = _write_views(tmp_path / "images", views), tmp_path / "out"
    head = f"error: no model could be built from the 4 images of {images}: "
    expected = {
        "turned": "6 of 6 pairs verified, but none has the baseline to start a model: photos "
        "taken from one spot (a panorama) or copies of one photo, or a wrong --camera-params",
        "apart": "only 0 of 6 pairs verified (15 or more inliers), too few to connect them; "
        "check that the photos overlap",
    }[kind]
    for _ in range(2):
        result = cli("reconstruct", images, out, *FAST)
        assert result.exit_code == 1, result.output
        assert result.output.strip().splitlines()[-1] == f"{head}{expected} (see OUT/report.html)"
        assert result.exception is None or isinstance(result.exception, SystemExit)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_models"] == 0
    assert summary["error"] == f"{head[len('error: ') :]}{expected}"
    assert f"error: {summary['error']}" in (out / "report.html").read_text()
