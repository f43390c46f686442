"""Identification for N links (kpservo.identify.articulated) on a synthetic two-joint chain with
known axes and command map, built here in NumPy (independent of the sim worlds), and the
keypoint tracks of a chain world (kpservo.sim.chain_tracks)."""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.identify.articulated import (
    ArticulatedConfig,
    identify_articulated,
    relative_poses,
)
from kpservo.identify.metrics import axis_angle_error_deg, line_distance
from kpservo.identify.segment import SegmentConfig, adjusted_rand_index
from kpservo.identify.synthetic import rodrigues

DT = 0.1
B = np.array([[1.0, 0.4], [-0.3, 1.0]])  # joint velocities = B u (not one-to-one)
A1 = np.array([0.2, -0.9, 0.4]) / np.linalg.norm([0.2, -0.9, 0.4])  # revolute axis
C1 = np.array([-0.15, 0.05, 1.0])  # a point on it, metres
E2 = np.array([0.9, 0.1, 0.3]) / np.linalg.norm([0.9, 0.1, 0.3])  # prismatic, in link 1 at q=0
SIGMA = 0.005  # depth noise, relative


def _two_joint_chain(seed: int = 0, T: int = 80):
    """Background plane, link 1 on a revolute joint (A1 through C1), link 2 sliding along E2 of
    link 1. -> P (T, N, 3), visible, labels, U (T−1, 2), q (T, 2) true joint values."""
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(T - 1, 2)) * np.array([0.6, 0.25])
    q = np.zeros((T, 2))
    for k in range(T - 1):  # turn back at the ranges, keeping q̇ = B u exact
        if np.any(np.abs(q[k] + B @ U[k] * DT) > [0.8, 0.08]):
            U[k] = -U[k]
        q[k + 1] = q[k] + B @ U[k] * DT
    bg = np.column_stack([rng.uniform(-0.5, 0.5, 80), rng.uniform(-0.4, 0.4, 80),
                          rng.uniform(1.45, 1.55, 80)])  # fmt: skip
    l1 = C1 + np.column_stack([rng.uniform(0.02, 0.25, 60), rng.uniform(-0.04, 0.04, 60),
                               rng.uniform(-0.03, 0.03, 60)])  # fmt: skip
    l2 = C1 + [0.28, 0.0, 0.0] + np.column_stack([rng.uniform(0.0, 0.2, 60),
                                                  rng.uniform(-0.04, 0.04, 60),
                                                  rng.uniform(-0.03, 0.03, 60)])  # fmt: skip
    X0 = np.concatenate([bg, l1, l2])
    labels = np.repeat([0, 1, 2], [80, 60, 60])
    P = np.zeros((T, len(X0), 3))
    for k in range(T):
        R1 = rodrigues(q[k, 0] * A1)
        t1 = C1 - R1 @ C1
        P[k, labels == 0] = X0[labels == 0]
        P[k, labels == 1] = X0[labels == 1] @ R1.T + t1
        P[k, labels == 2] = (X0[labels == 2] + q[k, 1] * E2) @ R1.T + t1
    P = P * (1.0 + SIGMA * rng.normal(size=(T, len(X0), 1)))
    return P, np.ones(P.shape[:2], bool), labels, U, q


def _config():
    return ArticulatedConfig(segment=SegmentConfig(depth_sigma_rel=SIGMA), dt_s=DT)


@pytest.fixture(scope="module")
def chain_model():
    P, vis, labels, U, q = _two_joint_chain()
    return identify_articulated(P, vis, U, _config()), labels, q


@pytest.mark.slow
def test_two_joint_chain_structure_and_axes(chain_model):
    model, labels, _ = chain_model
    seg = model.segmentation
    assert adjusted_rand_index(labels, seg.labels) > 0.95
    link = [int(np.bincount(labels[seg.labels == g]).argmax()) for g in model.node_group]
    assert link[0] == 0  # rooted at the static background
    edges = {(link[j.parent], link[j.child]): j for j in model.joints}
    assert set(edges) == {(0, 1), (1, 2)}
    rev, pri = edges[0, 1], edges[1, 2]
    assert (rev.joint_type, pri.joint_type) == ("revolute", "prismatic")
    assert axis_angle_error_deg(rev.axis_cam, A1) < 2.0
    assert line_distance(rev.point_cam, rev.axis_cam, C1, A1) < 0.01
    assert axis_angle_error_deg(pri.axis_cam, E2) < 3.0
    # sign convention: the component of largest magnitude is positive
    for j in (rev, pri):
        assert j.axis_cam[np.argmax(np.abs(j.axis_cam))] > 0
        assert np.linalg.norm(j.axis_cam) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
def test_two_joint_chain_q_and_input_map(chain_model):
    model, labels, q_true = chain_model
    seg = model.segmentation
    link = [int(np.bincount(labels[seg.labels == g]).argmax()) for g in model.node_group]
    assert model.q.shape == (q_true.shape[0], 2)
    signs = np.zeros(2)
    rows = np.zeros(2, int)
    for col, ji in enumerate(model.q_joint):
        j = model.joints[ji]
        true = q_true[:, link[j.child] - 1]
        axis = A1 if link[j.child] == 1 else E2
        signs[col] = np.sign(j.axis_cam @ axis)  # q is about / along +axis_cam
        rows[col] = link[j.child] - 1
        assert model.q[0, col] == pytest.approx(0.0, abs=1e-6)  # q = 0 at frame 0
        tol = 0.03 if j.joint_type == "revolute" else 0.006
        assert np.max(np.abs(model.q[:, col] - signs[col] * true)) < tol
    # M recovers B (rows in the model's joint order, each signed like its axis)
    expected = signs[:, None] * B[rows]
    np.testing.assert_allclose(model.M, expected, atol=0.08)


def test_relative_poses_match_a_direct_composition():
    rng = np.random.default_rng(3)
    Ra = np.stack([rodrigues(rng.normal(size=3)) for _ in range(4)])
    Rb = np.stack([rodrigues(rng.normal(size=3)) for _ in range(4)])
    ta, tb = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    R, t = relative_poses(Ra, ta, Rb, tb)
    p = rng.normal(size=3)
    for k in range(4):  # G_a(k) Δ_k = G_b(k) on any point
        np.testing.assert_allclose(Ra[k] @ (R[k] @ p + t[k]) + ta[k], Rb[k] @ p + tb[k], atol=1e-12)


@pytest.mark.parametrize(
    "shape_P, shape_vis, shape_U, match",
    [
        ((20, 30), (20, 30), (19, 2), "P must be"),
        ((20, 30, 3), (20, 29), (19, 2), "visible must be"),
        ((20, 30, 3), (20, 30), (20, 2), "U must be"),
        ((20, 30, 3), (20, 30), (19,), "U must be"),
    ],
)
def test_wrong_shapes_raise(shape_P, shape_vis, shape_U, match):
    with pytest.raises(ValueError, match=match):
        identify_articulated(np.ones(shape_P), np.ones(shape_vis, bool), np.zeros(shape_U))


def test_too_few_keypoints_raise():
    P = np.ones((20, 2, 3))
    with pytest.raises(ValueError, match="fewer than a rigid group needs"):
        identify_articulated(P, np.ones((20, 2), bool), np.zeros((19, 1)))


@pytest.mark.slow  # the segmentation runs before it can tell (50 s on the loaded CPU)
def test_nothing_moves_raises():
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-0.3, 0.3, 40), rng.uniform(-0.3, 0.3, 40), np.ones(40)])
    P = X[None] * (1.0 + 0.005 * rng.normal(size=(30, 40, 1)))
    with pytest.raises(ValueError, match="nothing moves"):
        identify_articulated(P, np.ones((30, 40), bool), rng.normal(size=(29, 2)), _config())


def test_chain_tracks_follow_the_kinematics():
    from kpservo.sim.chain import arm_rpr
    from kpservo.sim.chain_tracks import chain_tracks

    config = arm_rpr()
    tr = chain_tracks(config, 0, num_frames=30, depth_sigma_rel=0.0, pixel_sigma=0.0)
    n = config.num_joints
    assert tr.P.shape[0] == 30 and tr.U.shape == (29, n) and tr.q.shape == (30, n)
    np.testing.assert_allclose(np.diff(tr.q, axis=0), tr.U * tr.dt_s, atol=1e-12)  # q̇ = u
    lo, hi = np.array(config.joint_ranges).T
    assert np.all(tr.q >= lo - 1e-12) and np.all(tr.q <= hi + 1e-12)
    # noise-free: every visible point is its frame-0 position moved by its link's true pose
    for i in range(n + 1):
        m = tr.labels == i
        both = tr.visible[:, m] & tr.visible[0, m][None]
        pred = np.einsum("kab,nb->kna", tr.R[i], tr.P[0, m]) + tr.t[i][:, None]
        assert np.allclose(pred[both], tr.P[:, m][both], atol=1e-9)
    assert 0.3 < tr.visible.mean() < 1.0  # self-occlusion hides some, not all
    assert np.all(tr.visible.sum(0) >= 10)
    np.testing.assert_allclose(np.linalg.norm(tr.axes_cam, axis=1), 1.0)


def test_command_t_statistics_tell_a_dead_command():
    from kpservo.identify.articulated import command_t_statistics

    rng = np.random.default_rng(5)
    T, dt = 200, 0.1
    U = rng.normal(size=(T - 1, 3))
    M = np.array([[1.0, 0.3, 0.0], [0.0, -0.8, 0.0]])  # command 2 moves nothing
    q = np.concatenate([np.zeros((1, 2)), np.cumsum(U @ M.T * dt, axis=0)])
    q += 0.002 * rng.normal(size=q.shape)  # measurement noise: q̇ noise ≈ 0.03 per second
    ok = np.ones(T - 1, bool)
    M_fit = np.linalg.lstsq(U, (q[1:] - q[:-1]) / dt, rcond=None)[0].T
    t = command_t_statistics(q, ok, U, M_fit, dt)
    assert t.shape == (2, 3)
    assert t[0, 0] > 50 and t[1, 1] > 50 and t[0, 1] > 20  # real effects
    assert np.max(t[:, 2]) < 4  # |N(0, 1)|-sized


@pytest.mark.slow  # one identification of the two-joint chain
def test_a_command_whose_motion_nothing_shows_is_an_error():
    # a third command that drives nothing in view (a link that never shows, a dead actuator)
    P, vis, _, U, _ = _two_joint_chain()
    extra = np.random.default_rng(9).normal(size=(len(U), 1))
    with pytest.raises(ValueError, match=r"commands \[2\] move nothing in view"):
        identify_articulated(P, vis, np.column_stack([U, extra]), _config())
    with pytest.raises(ValueError, match="min_command_t"):
        ArticulatedConfig(min_command_t=0.0)
