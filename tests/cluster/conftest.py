"""Fixtures of the cluster tests (helpers in clusterkit.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from clusterkit import SWEEP, TINY, ablate


@pytest.fixture(scope="session")
def xla_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("xla_cache")


@pytest.fixture(scope="session")
def joblib_sweep(tmp_path_factory, xla_cache) -> Path:
    """The reference: the two-job sweep through the joblib launcher (conf/hydra/launcher/local)."""
    out = tmp_path_factory.mktemp("sweeps") / "joblib"
    ablate(["-m", *TINY, *SWEEP, "hydra/launcher=local", f"hydra.sweep.dir={out}"], xla_cache)
    assert (out / "summary.csv").is_file()
    return out
