"""OUT under stress: two runs at once, a full disk, a damaged database."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner
from groupmatch_cli.main import main

import groupmatch
from groupmatch.io import LOCK, output_lock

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
