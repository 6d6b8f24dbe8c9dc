"""Shared fixtures: where the public laser logs are, and a skip when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``../shared/data`` beside the clone (or ``$VORSLAM_SHARED_DATA``)."""
    env = os.environ.get("VORSLAM_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder; skips the test with a reason when it is absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"shared laser logs not found at {path} (CI has them at ../shared/data)")
    return path


@pytest.fixture(scope="session")
def worlds_dir() -> Path:
    """The project's world files (``data/worlds``)."""
    return REPO / "data" / "worlds"
