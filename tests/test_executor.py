"""Executors: the in-process loop and Ray tasks give the same results in the same order, and a
reconstruction on a local Ray instance writes the same files as one in this process."""

import hashlib
import os
import sys
from functools import partial

import pytest

from groupmatch.config import load_config
from groupmatch.errors import GroupmatchError
from groupmatch.executor import LocalExecutor, RayExecutor, identity, make_executor

ray = pytest.importorskip("ray", reason="Ray is a dev dependency: pip install -e .[dev]")


def _scaled(state, item):
    return state["factor"] * item, os.getpid()


def _fails_on_three(state, item):
    if item == 3:
        raise GroupmatchError(f"cannot decode item{item}.png: corrupt")
    return item


def test_local_executor_builds_state_once_and_keeps_order():
    calls = []

    def setup():
        calls.append(1)
        return {"factor": 3}

    out = list(LocalExecutor().map(_scaled, range(5), setup=setup))
    assert [v for v, _ in out] == [0, 3, 6, 9, 12]
    assert {pid for _, pid in out} == {os.getpid()}
    assert calls == [1]
    assert list(LocalExecutor().map(_scaled, [], setup=setup)) == [] and calls == [1]


def test_unknown_executor_is_a_clear_error():
    with pytest.raises(GroupmatchError, match="unknown executor 'dask'"):
        make_executor("dask")
    with pytest.raises(GroupmatchError, match="executor.type must be one of local, ray"):
        load_config(None, {"executor": {"type": "spark"}})


@pytest.fixture(scope="module")
def ray_instance():
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # a sandbox without the shared memory or sockets Ray needs
        pytest.skip(f"cannot start a local Ray instance here: {str(exc).splitlines()[0]}")
    # the workers cannot import this test module: send its functions by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def test_ray_executor_runs_items_in_workers_in_order(ray_instance):
    executor = RayExecutor()
    assert not executor.owns_instance and executor.max_in_flight == 4
    items = list(range(23))  # more than max_in_flight: results must still come in order
    out = list(executor.map(_scaled, iter(items), setup=partial(identity, {"factor": 2})))
    assert [v for v, _ in out] == [2 * i for i in items]
    assert os.getpid() not in {pid for _, pid in out}
    executor.close()
    assert ray.is_initialized()  # it did not start the instance, so it leaves it running


def test_ray_executor_reraises_groupmatch_errors_as_one_line(ray_instance):
    executor = RayExecutor()
    with pytest.raises(GroupmatchError, match=r"^cannot decode item3.png: corrupt$"):
        list(executor.map(_fails_on_three, range(6), setup=partial(identity, None)))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from groupmatch.synthetic import synthesize

    out = tmp_path_factory.mktemp("executor") / "scene"
    synthesize(out, num_images=8, seed=3, size=(320, 240))
    return out / "images"


def _md5(path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


@pytest.mark.slow
def test_reconstruction_on_ray_writes_the_same_files(ray_instance, scene, tmp_path, one_thread):
    # Ray gives each task one CPU (one thread); with several threads the matchers' scores can
    # differ in their last digits between processes (docs/reliability.md), so the local run
    # uses one thread too and the files must be byte-identical.
    from groupmatch.pipeline import reconstruct

    summaries = {}
    for kind in ("local", "ray"):
        config = load_config(None, {"features": {"max_keypoints": 256}, "executor": {"type": kind}})
        summaries[kind] = reconstruct(scene, tmp_path / kind, config, progress=False)
    assert summaries["local"]["groups"] < 8  # groupwise passes ran, not only pairwise matching
    for name in ("features.h5", "overlap.npy", "pairs.txt", "groups.json", "tracks.h5"):
        assert _md5(tmp_path / "local" / name) == _md5(tmp_path / "ray" / name), name
    assert _md5(tmp_path / "local" / "matches.h5") == _md5(tmp_path / "ray" / "matches.h5")
    for key in ("registered", "num_points3D", "mean_reproj_error", "passes", "pairs"):
        assert summaries["local"][key] == summaries["ray"][key], key
