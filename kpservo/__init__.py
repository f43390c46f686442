"""kpservo: pose-based visual servoing with keypoint tracking.

Layout and conventions: docs/architecture.md.
"""

import os as _os

# Headless rendering by default (EGL through Mesa on CPU machines, NVIDIA's EGL on GPUs). Set
# before anything imports mujoco; a user's own MUJOCO_GL wins.
_os.environ.setdefault("MUJOCO_GL", "egl")

# XLA:CPU's legacy loop emitters instead of its fusion emitters, unless the user's XLA_FLAGS
# names the option: on this project's CPU programs the fusion emitters run elementwise graphs
# of small-matrix arithmetic several times slower (RANSAC's 3-point fits: 23 -> 2.6 ms for 120
# frames x 128 hypotheses; the engine's step at B = 1: 870 -> 1,860 steps/s; identification
# of a three-link chain: 5.3 -> 3.2 s; docs/architecture.md, "XLA:CPU flags"). Read when the
# first backend starts, so it must be set before any JAX computation; CPU only (GPU untouched).
# An XLA that does not know a flag aborts the process at start, so the flag is only added for
# the jaxlib line it was measured on (0.10; the GPU image's jaxlib 0.11.2 rejects it).


def _jaxlib_knows_cpu_emitter_flag() -> bool:
    from importlib import metadata

    try:
        return metadata.version("jaxlib").startswith("0.10.")
    except metadata.PackageNotFoundError:
        return False


if (
    "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", "")
    and _jaxlib_knows_cpu_emitter_flag()
):
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()

__version__ = "0.1.0"
