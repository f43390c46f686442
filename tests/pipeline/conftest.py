"""A small identification on the simulated T-shape, shared by the pipeline tests."""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.pipeline.identification import IdentificationConfig, run_identification
from kpservo.sim.explore import ExploreConfig, explore
from kpservo.sim.tshape import TShapeConfig, TShapeWorld

WORLD = dict(fovy_deg=35.0, slide_range_m=0.08, hinge_range_deg=120.0)


@pytest.fixture(scope="session")
def tshape_identification():
    """(world config, Identification, frames, T_ref): default 120-step excitation, seed 3."""
    cfg = TShapeConfig(seed=3, **WORLD)
    with TShapeWorld(cfg) as world:
        world.reset(qpos=np.zeros(3))
        T_ref = world.body_pose_cam()
        u = explore(3, world.joint_range, np.zeros(3), ExploreConfig(steps=120, dt_s=cfg.dt_s))
        ident, frames = run_identification(world, world, u, cfg.dt_s, IdentificationConfig(seed=3))
    return cfg, ident, frames, T_ref
