"""Helpers of the cluster tests: a tiny smoke ablation run through experiments/ablate.py
in subprocesses (every launcher starts its own processes anyway), one XLA cache per session so
that the launchers after the first reuse its compiled program."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
APP = ROOT / "experiments" / "ablate.py"
# The smoke ablation shrunk to a minute or two on a busy 2-core CPU: 2 noise cells x 4 worlds
# a job; the two-job sweep varies the gains (a traced axis), so both jobs share one program.
TINY = [
    "ablation=smoke",
    "worlds=4",
    "engine.num_keypoints=16",
    "engine.num_hypotheses=8",
    "engine.ident_steps=30",
    "engine.servo_steps=20",
    "vmap.pixel_sigma_px=[0.3,12.0]",
]
SWEEP = ["cell.gains=paper,soft"]


def app_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(
        JAX_PLATFORMS="cpu",
        MUJOCO_GL=env.get("MUJOCO_GL", "egl"),
        HYDRA_FULL_ERROR="1",
        RAY_USAGE_STATS_ENABLED="0",  # no telemetry calls from the test cluster
        RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0",  # Ray keeps 127.0.0.1: loopback only
    )
    return env


def ablate(
    args, cache: Path, timeout: int = 900, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run experiments/ablate.py with ``args`` (``env`` added to the app's environment); fail
    the test with its output tail if it fails."""
    cmd = [sys.executable, str(APP), *args, f"jax_cache_dir={cache}"]
    proc = subprocess.run(cmd, env={**app_env(), **(env or {})}, capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return proc
