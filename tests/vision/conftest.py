"""Fixtures of the vision tests."""

from __future__ import annotations

import numpy as np
import pytest
from vision_synth import texture


@pytest.fixture(scope="session")
def tex() -> np.ndarray:
    return texture()


@pytest.fixture(autouse=True, scope="session")
def _few_torch_threads():
    try:
        import torch

        torch.set_num_threads(2)
    except ImportError:  # pragma: no cover
        pass
