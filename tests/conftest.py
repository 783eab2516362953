"""Shared fixtures: paths to the shared datasets and small synthetic scenes made once a session."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"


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
