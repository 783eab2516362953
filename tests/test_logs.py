"""What a run prints and what it logs: progress bars and messages on the terminal (fewer with
--quiet, debug ones with --verbose), and everything, pycolmap's own log included, in OUT/log.txt."""

import re
import subprocess
import sys

import pytest

GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ \S+\.cc:\d+\]", re.M)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from groupmatch.synthetic import synthesize

    out = tmp_path_factory.mktemp("logs") / "scene"
    synthesize(out, num_images=8, seed=3, size=(320, 240))
    return out / "images"


def run_cli(images, out, *flags) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "groupmatch_cli.main", "reconstruct", str(images), str(out)]
    cmd += ["--features", "sift", "--matcher", "nn", *flags]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    return result


def test_default_run_shows_progress_and_logs_pycolmap_to_file(scene, tmp_path):
    result = run_cli(scene, tmp_path / "out")
    for bar in ("features:", "matching:"):
        assert re.search(bar + r" 100%\|", result.stderr), bar
    assert "groupmatch: verified" in result.stderr
    assert result.stdout.startswith("registered 8/8 images")
    assert not GLOG_LINE.search(result.stderr)  # pycolmap's log is not on the terminal...
    log = (tmp_path / "out" / "log.txt").read_text()
    assert GLOG_LINE.search(log) and "incremental_pipeline.cc" in log  # ...but in the file
    assert "DEBUG groupmatch: reconstruct" in log and "INFO groupmatch: verified" in log


def test_quiet_prints_only_the_result(scene, tmp_path):
    result = run_cli(scene, tmp_path / "out", "--quiet")
    assert result.stderr == ""
    assert result.stdout.startswith("registered 8/8 images")
    assert "INFO groupmatch: verified" in (tmp_path / "out" / "log.txt").read_text()


def test_verbose_prints_debug_messages(scene, tmp_path):
    result = run_cli(scene, tmp_path / "out", "--verbose")
    assert "groupmatch: reconstruct " in result.stderr  # the debug line with the configuration
    assert not GLOG_LINE.search(result.stderr)
