"""Shared fixtures. Tests that read ../shared/data skip with a reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
REDKITCHEN = SHARED_DATA / "redkitchen-300-349"


@pytest.fixture(scope="session")
def redkitchen_dir() -> Path:
    """The real RGB-D frames beside the checkout (non-commercial licence, never copied in)."""
    if not REDKITCHEN.is_dir():
        pytest.skip(
            f"real RGB-D frames not found at {REDKITCHEN} "
            "(../shared/data is only beside the dev checkout and in CI)"
        )
    return REDKITCHEN


# The three windows of the same kitchen that every relative-pose change is judged on.
REDKITCHEN_WINDOWS = ("redkitchen-300-349", "redkitchen-600-649", "redkitchen-900-949")


@pytest.fixture(scope="session", params=REDKITCHEN_WINDOWS)
def redkitchen_window(request) -> Path:
    """Each real RGB-D window in turn; skips (with the reason) where it is absent."""
    path = SHARED_DATA / request.param
    if not path.is_dir():
        pytest.skip(
            f"real RGB-D window not found at {path} "
            "(../shared/data is only beside the dev checkout and in CI)"
        )
    return path
