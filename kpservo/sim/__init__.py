"""Simulated worlds: the MuJoCo T-shape (pixel level), its MJX batch, and the keypoint-level
observation model.

Importing this package sets ``MUJOCO_GL=egl`` unless already set (headless rendering).
Heavy pieces import lazily: ``kpservo.sim.mjx_world`` (JAX + MJX) and ``kpservo.sim.observe``
(pure JAX) are separate modules.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from kpservo.sim.tshape import TShapeConfig, TShapeWorld  # noqa: E402

__all__ = ["TShapeConfig", "TShapeWorld"]
