"""kpservo: pose-based visual servoing with keypoint tracking.

Layout and conventions: docs/architecture.md.
"""

import os as _os

# Headless rendering by default (EGL through Mesa on CPU machines, NVIDIA's EGL on GPUs). Set
# before anything imports mujoco; a user's own MUJOCO_GL wins.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
