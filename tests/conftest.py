"""Shared fixtures: paths to the shared datasets and small synthetic scenes made once a session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# With pytest-xdist each worker gets its share of the cores, and so do the groupmatch processes
# the tests start (they read OMP_NUM_THREADS when torch loads): torch on more threads than
# cores is many times slower.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    os.environ["OMP_NUM_THREADS"] = str(_share)

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a module's tests. The test machines' cores are shared, and
    oversubscribed threads make torch many times slower. One thread also makes LightGlue's scores
    the same in every process (docs/reliability.md)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def pair_estimates(out: Path) -> tuple[dict[str, float], dict[str, float]]:
    """Of a groupwise run in ``out``: every pair's overlap estimate (the larger way, under both
    ``names_to_pair`` keys), and the pairs its CoMatcher passes matched (matches.h5 contexts)
    with theirs."""
    from groupmatch.io import pair_contexts
    from groupmatch.pipeline import pair_estimates as estimates

    estimate = estimates(out)
    contexts = pair_contexts(out / "matches.h5")
    passed = {k: estimate[k] for k, c in contexts.items() if c and "sources" in c}
    return estimate, passed


def dataset(name: str) -> Path:
    path = DATASETS / name
    if not path.is_dir():
        pytest.skip(f"{path} is not available")
    return path


@pytest.fixture(scope="session")
def fountain() -> Path:
    return dataset("fountain-P11")


@pytest.fixture(scope="session")
def sample_fountain() -> Path:
    return ROOT / "data_samples" / "fountain"


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory) -> Path:
    """The scene of the README's check: ``groupmatch synth scene --images 20 --seed 7``."""
    from groupmatch.synthetic import synthesize

    out = tmp_path_factory.mktemp("synth") / "scene"
    synthesize(out, num_images=20, seed=7)
    return out
