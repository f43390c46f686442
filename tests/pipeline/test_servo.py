"""Servo stage end to end on the rendered T-shape, and its ground-truth baseline."""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.control import ControllerConfig
from kpservo.pipeline.servo import Servo, ServoConfig, run_gt_servo
from kpservo.pipeline.tshape_run import pose_error
from kpservo.sim.tshape import TShapeWorld


@pytest.mark.slow
def test_servo_reaches_goal(tshape_identification):
    cfg, ident, _, T_ref = tshape_identification
    with TShapeWorld(cfg) as world:
        pts = world.top_face_points(200, seed=1)
        q_goal, q_start = np.array([0.04, -0.03, 0.6]), np.array([-0.03, 0.02, -0.4])
        world.reset(qpos=q_goal)
        goal = world.capture()
        T_goal = world.body_pose_cam()
        servo = Servo(ident, ServoConfig(controller=ControllerConfig(max_steps=150)))
        q_star = servo.goal_config(goal)
        world.reset(qpos=q_start)
        res = servo.run(world, world, q_star, truth=lambda: pose_error(world, T_goal, pts))
        et, er = pose_error(world, T_goal, pts)
    assert res.converged, res.status
    assert et < 5e-3 and er < 1.0, (et, er)
    # the loop never commanded a non-finite u, and logged every step
    assert np.all(np.isfinite(res.log["u"]))
    assert len(res.log["q"]) == res.steps
    # true error decreased overall
    assert res.log["true_error_t_m"][-1] < 0.5 * res.log["true_error_t_m"][0]


def test_gt_servo_converges(tshape_identification):
    cfg, ident, _, T_ref = tshape_identification
    import jax.numpy as jnp

    with TShapeWorld(cfg) as world:
        world.reset(qpos=np.array([0.05, 0.0, 0.8]))
        T_goal = world.relative_pose(world.body_pose_cam(), T_ref)
        q_goal = np.asarray(
            ident.space.to_config(
                jnp.asarray(T_goal.R, jnp.float32), jnp.asarray(T_goal.t, jnp.float32)
            )
        )
        world.reset(qpos=np.array([-0.04, 0.03, -0.5]))

        def true_config():
            D = world.relative_pose(world.body_pose_cam(), T_ref)
            return np.asarray(
                ident.space.to_config(jnp.asarray(D.R, jnp.float32), jnp.asarray(D.t, jnp.float32))
            )

        res = run_gt_servo(ident, world, true_config, q_goal, ControllerConfig(max_steps=200))
        q_final = world.qpos
    assert res.converged
    np.testing.assert_allclose(q_final, [0.05, 0.0, 0.8], atol=5e-3)


def test_controller_config_is_validated():
    with pytest.raises(ValueError, match="gains"):
        ControllerConfig(kp=-0.1)
    with pytest.raises(ValueError, match="kp must be positive"):
        ControllerConfig(kp=0.0)
    with pytest.raises(ValueError, match="u_max"):
        ControllerConfig(u_max=(0.1, -1.0, 0.2))
