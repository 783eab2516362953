"""Interruptions and repeat runs: SIGKILL at several stages, then a rerun that finishes with the
same model as an uninterrupted run; SIGTERM stops cleanly (exit 143) and resumes, inside the
features stage too; two single-threaded runs give byte-identical matches."""

import hashlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

pytestmark = pytest.mark.slow

ARGS = ["--max-keypoints", "256", "--quiet"]
# each marker is a file that appears while a stage runs (a temporary) or when the one before ends
KILL_MARKERS = ["features.h5.tmp", "pairs.txt", "tracks.h5", "database.db.tmp", "sparse.tmp"]


def command(images: Path, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "groupmatch_cli.main",
        "reconstruct",
        str(images),
        str(out),
        *ARGS,
    ]


def _env(threads: int | None) -> dict | None:
    return None if threads is None else {**os.environ, "OMP_NUM_THREADS": str(threads)}


def run_to_end(images: Path, out: Path, threads: int | None = None) -> None:
    result = subprocess.run(
        command(images, out), capture_output=True, text=True, timeout=900, env=_env(threads)
    )
    assert result.returncode == 0, result.stderr[-2000:]


def run_and_kill(images: Path, out: Path, marker: str, timeout: float = 600) -> bool:
    """Start a run and SIGKILL it as soon as ``out/marker`` exists; False if it ended first."""
    proc = subprocess.Popen(command(images, out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    start = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - start < timeout:
            if (out / marker).exists():
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return True
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]
    return False


def model_signature(path: Path) -> tuple[int, int, dict[str, np.ndarray]]:
    rec = pycolmap.Reconstruction(str(path))
    poses = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        pose = image.cam_from_world()
        poses[image.name] = np.concatenate([pose.rotation.quat, pose.translation])
    return rec.num_reg_images(), rec.num_points3D(), poses


def assert_same_model(out, reference) -> None:
    """OUT's model has the reference's images, points and poses (to 1e-6)."""
    registered, points, poses = model_signature(out / "sparse" / "0")
    ref_registered, ref_points, ref_poses = model_signature(reference / "sparse" / "0")
    assert (registered, points) == (ref_registered, ref_points)
    for name, pose in ref_poses.items():
        np.testing.assert_allclose(poses[name], pose, atol=1e-6)


def md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from groupmatch.synthetic import synthesize

    out = tmp_path_factory.mktemp("interrupt") / "scene"
    synthesize(out, num_images=10, seed=3, size=(320, 240))
    return out / "images"


@pytest.fixture(scope="module")
def reference(small_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "out"
    run_to_end(small_scene, out)
    return out


@pytest.fixture(scope="module")
def reference_one_thread(small_scene, tmp_path_factory):
    # One thread: with several, the matchers' scores can differ in their last digits between
    # processes (about one in 16 here; docs/reliability.md), which a byte comparison would see.
    out = tmp_path_factory.mktemp("reference1") / "out"
    run_to_end(small_scene, out, threads=1)
    return out


def test_two_runs_are_identical(small_scene, reference_one_thread, tmp_path):
    first, second = reference_one_thread, tmp_path / "second"
    run_to_end(small_scene, second, threads=1)
    for name in ("matches.h5", "features.h5", "overlap.npy", "pairs.txt", "groups.json"):
        assert md5(second / name) == md5(first / name), name
    assert (
        model_signature(second / "sparse" / "0")[:2] == model_signature(first / "sparse" / "0")[:2]
    )


def test_killed_at_every_stage_then_resumed(small_scene, reference, tmp_path):
    out = tmp_path / "out"
    killed = [m for m in KILL_MARKERS if run_and_kill(small_scene, out, m)]
    assert len(killed) >= 3, killed  # most kill points were reached before the run ended
    for leftover in out.glob("*.tmp"):  # a killed stage may leave a temporary ...
        assert leftover.name.endswith(".tmp")
    run_to_end(small_scene, out)  # ... which the rerun never trusts
    assert not list(out.glob("*.tmp"))
    assert_same_model(out, reference)
    assert md5(out / "pairs.txt") == md5(reference / "pairs.txt")


def run_and_terminate(images: Path, out: Path, ready) -> subprocess.CompletedProcess:
    """Start a single-threaded run (progress bars on) and SIGTERM it once ``ready(out, stderr)``."""
    err_path = out.parent / f"{out.name}.stderr"
    cmd = [c for c in command(images, out) if c != "--quiet"]
    with open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=_env(1))
        start = time.monotonic()
        try:
            while proc.poll() is None and time.monotonic() - start < 600:
                if ready(out, err_path.read_text(errors="replace")):
                    os.kill(proc.pid, signal.SIGTERM)
                    break
                time.sleep(0.005)
            proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return subprocess.CompletedProcess(cmd, proc.returncode, "", err_path.read_text())


def _some_features_done(out: Path, stderr: str) -> bool:
    return re.search(r"features: +\d+%\|[^\r\n]*\| [1-7]/10 ", stderr) is not None


def _matching_started(out: Path, stderr: str) -> bool:
    return (out / "tracks.h5").exists()


def test_sigterm_stops_cleanly_and_resumes(small_scene, reference_one_thread, tmp_path):
    from groupmatch.io import list_feature_names

    out = tmp_path / "out"
    for ready in (_some_features_done, _matching_started):
        result = run_and_terminate(small_scene, out, ready)
        assert result.returncode == 143, result.stderr[-2000:]
        assert result.stderr.rstrip().endswith("terminated: rerun the same command to resume")
        assert "Traceback" not in result.stderr
        assert not list(out.rglob("*.tmp")), list(out.rglob("*.tmp"))  # no temporary left
        log = (out / "log.txt").read_text()
        assert "SIGTERM" not in log and "stack trace" not in log  # no glog failure dump
        if ready is _some_features_done:  # the images done are kept
            done = len(list_feature_names(out / "features.h5"))
            assert 1 <= done < 10, done
    # the second run went on from the images of the first
    assert f"features: {done} of 10 images already in features.h5, extracting {10 - done}" in log
    run_to_end(small_scene, out, threads=1)
    assert not list(out.rglob("*.tmp"))
    assert_same_model(out, reference_one_thread)
    for name in ("matches.h5", "pairs.txt", "groups.json"):
        assert md5(out / name) == md5(reference_one_thread / name), name


def test_sigterm_landing_in_a_callback_is_not_lost():
    # Python cannot raise from a weakref callback ("Exception ignored in ..."): a SIGTERM that
    # lands there once let a whole run go on to the end
    import weakref

    from groupmatch.errors import Terminated
    from groupmatch_cli.common import sigterm_as_interrupt

    class Thing:
        pass

    def on_collect(ref):
        os.kill(os.getpid(), signal.SIGTERM)
        sum(range(100_000))  # the handler runs here, inside the callback

    stopped = False
    previous = signal.getsignal(signal.SIGTERM)
    try:
        with sigterm_as_interrupt():
            thing = Thing()
            ref = weakref.ref(thing, on_collect)  # noqa: F841
            del thing
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                sum(range(1000))
    except Terminated:
        stopped = True
    assert stopped
    assert signal.getsignal(signal.SIGTERM) is previous
