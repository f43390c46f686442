"""Simulated worlds: the MuJoCo T-shape (pixel level), the RVR+ twin, the MJX batch world, and
the keypoint-level observation model.

Importing this package sets ``MUJOCO_GL=egl`` unless already set (headless rendering) and loads
nothing else: ``kpservo.sim.observe`` (pure JAX) and ``kpservo.sim.camera`` do not load MuJoCo;
``TShapeConfig``/``TShapeWorld`` below load ``kpservo.sim.tshape`` (MuJoCo) on first use.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["TShapeConfig", "TShapeWorld"]


def __getattr__(name: str):
    if name in __all__:
        from kpservo.sim import tshape

        return getattr(tshape, name)
    raise AttributeError(f"module 'kpservo.sim' has no attribute {name!r}")
