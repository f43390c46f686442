"""The chain servo (kpservo.control.chain_servo) on arm_rrr at keypoint level: ground-truth
identification (control.chain_truth), noise-free keypoints (sim.chain_tracks.observe_keypoints)."""

import numpy as np
import pytest

from kpservo.control.chain_servo import ChainServoConfig
from kpservo.control.chain_truth import model_from_truth
from kpservo.pipeline.chain_servo import (
    chain_success,
    servo_chain,
    servo_chain_oracle,
)
from kpservo.sim.chain import arm_rrr
from kpservo.sim.chain_tracks import chain_tracks, observe_keypoints
from kpservo.sim.chain_world import ChainWorld

Q_START = np.array([-0.4, -0.1, -0.5])
Q_GOAL = np.array([0.5, -0.6, 0.4])


@pytest.fixture(scope="module")
def chain():
    config = arm_rrr()
    world = ChainWorld(config)
    tracks = chain_tracks(config, 0, num_frames=20, depth_sigma_rel=0.0, pixel_sigma=0.0)
    yield config, world, tracks, model_from_truth(world, tracks)
    world.close()


def _observer(config, world, kps, hide=None):
    """Noise-free keypoints now; ``hide(step) -> labels to hide`` (the step count is the
    number of observations so far)."""
    count = [0]

    def observe():
        P, vis = observe_keypoints(config, world.link_poses(), kps)
        gone = hide(count[0]) if hide is not None else ()
        count[0] += 1
        m = np.isin(kps.labels, list(gone))
        return np.where(m[:, None], np.nan, P), vis & ~m

    return observe


def _goal(config, world, kps, q):
    world.reset(q)
    return observe_keypoints(config, world.link_poses(), kps)


def test_observe_keypoints_matches_the_tracks(chain):
    config, world, tracks, _ = chain
    for k in (0, 11, 19):
        world.reset(tracks.q[k])
        P, vis = observe_keypoints(config, world.link_poses(), tracks.keypoints())
        np.testing.assert_array_equal(vis, tracks.visible[k])
        np.testing.assert_allclose(P[vis], tracks.P[k][vis], atol=1e-9)


def test_converges_like_the_oracle(chain):
    config, world, tracks, model = chain
    kps = tracks.keypoints()
    goal = _goal(config, world, kps, Q_GOAL)
    world.reset(Q_START)
    res = servo_chain(model, world, _observer(config, world, kps), goal, dt=config.dt_s)
    assert res.status == "converged", (res.status, res.events)
    ok = chain_success(config, Q_START, world.joint_values(), Q_GOAL)
    assert ok["strict"] and ok["cns"], ok
    assert not res.log["held"].any()
    world.reset(Q_START)
    oracle = servo_chain_oracle(world, Q_GOAL)
    assert oracle.status == "converged"
    assert abs(res.steps - oracle.steps) <= 3, (res.steps, oracle.steps)


def test_hidden_link_holds_its_joints_and_is_reacquired(chain):
    config, world, tracks, model = chain
    kps = tracks.keypoints()
    goal = _goal(config, world, kps, Q_GOAL)
    world.reset(Q_START)
    hidden = range(5, 20)  # link 2's keypoints gone for these observations
    observe = _observer(config, world, kps, lambda k: (2,) if k in hidden else ())
    res = servo_chain(model, world, observe, goal, dt=config.dt_s,
                      truth=lambda: {"q": world.joint_values()})  # fmt: skip
    assert res.status == "converged", (res.status, res.events)
    meas = res.log["joint_measured"].astype(bool)
    u, q_true = res.log["u"], res.log["true_q"]
    held = ~meas[:, 1]
    # link 2 hidden: the joint into it (1) and out of it (2) hold, the waist (0) goes on
    assert held.sum() >= len(hidden) - 1
    np.testing.assert_array_equal(held, ~meas[:, 2])
    assert np.all(u[held][:, 1:] == 0.0)
    assert np.any(np.abs(u[held][:, 0]) > 1e-3)
    rows = np.flatnonzero(held)
    # held joints did not move (the world's mass-matrix coupling leaves ~1e-5 rad)
    assert np.ptp(q_true[rows][:, 1:], axis=0).max() < 1e-4
    assert not res.log["held"].any()  # the chain as a whole was never stopped
    text = " ".join(e for _, e in res.events)
    assert "held: not measurable" in text and "re-acquired" in text
    ok = chain_success(config, Q_START, world.joint_values(), Q_GOAL)
    assert ok["strict"], ok


def test_goal_without_a_link_is_an_error(chain):
    config, world, tracks, model = chain
    kps = tracks.keypoints()
    P, vis = _goal(config, world, kps, Q_GOAL)
    vis = vis & (kps.labels != 3)
    world.reset(Q_START)
    with pytest.raises(ValueError, match=r"goal observation.*node 3.*0 visible keypoints"):
        servo_chain(model, world, _observer(config, world, kps), (P, vis), dt=config.dt_s)


def test_nothing_measurable_stops_the_chain_and_ends_lost(chain):
    config, world, tracks, model = chain
    kps = tracks.keypoints()
    goal = _goal(config, world, kps, Q_GOAL)
    world.reset(Q_START)
    observe = _observer(config, world, kps, lambda k: (0, 1, 2, 3) if k >= 3 else ())
    cfg = ChainServoConfig(max_lost=4)
    res = servo_chain(model, world, observe, goal, cfg, dt=config.dt_s)
    assert res.status.startswith("lost: pose untrustworthy for 5 steps"), res.status
    assert res.log["held"][-4:].all() and np.all(res.log["u"][-4:] == 0.0)
    assert np.all(world.data.qvel == 0.0)


def test_config_is_checked():
    with pytest.raises(ValueError, match="min_points"):
        ChainServoConfig(min_points=2)
    with pytest.raises(ValueError, match="measurement_gain"):
        ChainServoConfig(measurement_gain=0.0)
