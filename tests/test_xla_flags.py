"""``import kpservo`` turns XLA:CPU's fusion emitters off unless XLA_FLAGS names the option
(kpservo/__init__.py; why: docs/architecture.md, "XLA:CPU flags")."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_PRINT = "import os, kpservo; print(os.environ.get('XLA_FLAGS', ''))"


def _flags_after_import(xla_flags: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    out = subprocess.run([sys.executable, "-c", _PRINT], env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    return out.stdout.strip()


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        (None, "--xla_cpu_use_fusion_emitters=false"),
        ("", "--xla_cpu_use_fusion_emitters=false"),
        (
            "--xla_force_host_platform_device_count=2",
            "--xla_force_host_platform_device_count=2 --xla_cpu_use_fusion_emitters=false",
        ),
        # the user's own setting of the option stands
        ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters=true"),
    ],
)
def test_fusion_emitters_off_unless_the_user_says(given, expected):
    assert _flags_after_import(given) == expected


def test_flag_reaches_the_backend():
    # the flag is read when the first backend starts: a computation after the import runs
    # under it (XLA aborts the process on a flag it does not know)
    code = "import kpservo, jax.numpy as jnp; print(float((jnp.arange(4.0) * 2).sum()))"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    assert out.stdout.strip() == "12.0"


@pytest.mark.parametrize(
    ("version", "known"), [("0.10.2", True), ("0.10.0", True), ("0.11.2", False), ("1.0.0", False)]
)
def test_the_flag_is_added_only_for_the_jaxlib_that_knows_it(monkeypatch, version, known):
    # jaxlib 0.11.2 (the GPU machines' image) aborts at start on the flag: "Unknown flag in
    # XLA_FLAGS: --xla_cpu_use_fusion_emitters=false"
    from importlib import metadata

    import kpservo

    monkeypatch.setattr(metadata, "version", lambda name: version)
    assert kpservo._jaxlib_knows_cpu_emitter_flag() is known
