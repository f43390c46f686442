"""The RVR path end to end on the MuJoCo twin: identify the paper's two sequences, servo one DoF
at a time, reach a planar goal by turn–drive–turn, and the per-method sequence analysis.

Acceptance: the 1-DoF servo ends within 2 cm and 2° of a goal pose; the planar
goal reach is reported (printed) with its final errors. Ground truth comes from the twin only.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kpservo.geometry.se2 import wrap_angle
from kpservo.pipeline.identification import Identification, record_excitation
from kpservo.pipeline.rvr import (
    AnalysisConfig,
    AxisModel,
    AxisServo,
    ExcitationConfig,
    PlanarServo,
    analyse_sequence,
    identify_rvr,
)
from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

CFG = RVRTwinConfig(seed=2)  # default imperfections: 1 % tread asymmetry, 3 % slip, 4 mm ICR
T_START = np.array([-0.24, 0.02, math.radians(5.0)])
R_START = np.array([0.06, -0.03, math.radians(40.0)])


@pytest.fixture(scope="module")
def twin():
    with RVRTwin(CFG) as tw:
        yield tw


@pytest.fixture(scope="module")
def sequences(twin):
    """The paper's two sequences (T = 16 straight, T = 36 turn), frames and true poses."""
    out = {}
    for kind, start in (("translation", T_START), ("rotation", R_START)):
        u = ExcitationConfig(kind).commands()
        twin.reset(pose_2d=start)
        poses = [twin.pose_2d]
        frames = record_excitation(twin, _Logged(twin, poses), u, CFG.dt_s)
        out[kind] = (frames, u, np.asarray(poses))
    return out


class _Logged:
    """The twin as actuator, logging the true pose after every command."""

    num_inputs = 2

    def __init__(self, twin, poses):
        self.twin, self.poses = twin, poses

    def apply(self, u, dt):
        self.twin.apply(u, dt)
        self.poses.append(self.twin.pose_2d)

    def stop(self):
        self.twin.stop()


@pytest.fixture(scope="module")
def idents(sequences):
    return {k: identify_rvr(f, u, CFG.dt_s) for k, (f, u, _) in sequences.items()}


def _R_cam_W(twin):
    return np.asarray(twin.T_cam_W.R)


def test_identification_finds_the_commanded_dof(twin, idents):
    it, ir = idents["translation"], idents["rotation"]
    assert it.fit["kind"] == "translation" and it.dims[0] == 1
    assert ir.fit["kind"] == "rotation" and ir.dims == (0, 1)
    at, ar = AxisModel.from_identification(it), AxisModel.from_identification(ir)
    # Directions against the twin's truth: forward at I_0, and the floor normal.
    fwd = _R_cam_W(twin) @ np.array([math.cos(T_START[2]), math.sin(T_START[2]), 0.0])
    assert abs(np.dot(at.axis, fwd)) > 0.999
    up = _R_cam_W(twin) @ np.array([0.0, 0.0, 1.0])
    assert abs(np.dot(ar.axis, up)) > 0.999
    # Gains: the twin delivers (1 - slip) of v and of ω (test_rvr_units checks that closed form).
    assert abs(at.gain) == pytest.approx(1 - CFG.slip, rel=0.03)
    assert abs(ar.gain) == pytest.approx(1 - CFG.slip, rel=0.03)
    # Signs: +v moves along +forward; +ω turns counter-clockwise seen from above.
    assert np.sign(at.gain) == np.sign(np.dot(at.axis, fwd))
    assert np.sign(ar.gain) == np.sign(np.dot(ar.axis, up))
    assert at.sigma_ratio > 10 and ar.sigma_ratio > 10
    # The rotation's pivot is the twin's turning point (ICR offset ahead of the centre).
    x, y, th = R_START
    icr = np.array([x, y, 0.0]) + CFG.icr_offset_m * np.array([math.cos(th), math.sin(th), 0])
    icr_cam = _R_cam_W(twin) @ icr + np.asarray(twin.T_cam_W.t)
    np.testing.assert_allclose(np.asarray(ir.space.pivot)[:2], icr_cam[:2], atol=0.01)
    # The unwrapped rotation coordinate follows the true heading over more than a full turn.
    q_r = ir.q[:, 3] * np.sign(ar.gain)
    true = np.asarray(idents_true_heading(R_START, ir))
    assert q_r[-1] > 2 * math.pi
    np.testing.assert_allclose(q_r, true, atol=math.radians(1.5))


def idents_true_heading(start, ident):
    """Heading change of the twin's rotation sequence from its commands and the kinematics."""
    from kpservo.sim.rvr import body_velocity

    h = [0.0]
    for u in ident.commands:
        h.append(h[-1] + body_velocity(u, CFG)[2] * CFG.dt_s)
    return h


def test_identification_saves_and_loads(idents, tmp_path):
    p = idents["rotation"].save(tmp_path / "rot.npz")
    back = Identification.load(p)
    assert AxisModel.from_identification(back) == AxisModel.from_identification(idents["rotation"])
    np.testing.assert_allclose(back.q, idents["rotation"].q)


def _turning_point(pose):
    x, y, th = pose
    return np.array([x, y]) + CFG.icr_offset_m * np.array([math.cos(th), math.sin(th)])


def test_axis_servo_translation_reaches_goal_pose(twin, idents):
    servo = AxisServo(idents["translation"])
    goal = T_START + np.array([0.38 * math.cos(T_START[2]), 0.38 * math.sin(T_START[2]), 0.0])
    twin.reset(pose_2d=goal)
    s_goal = servo.measure(twin.capture())
    start = T_START + np.array([0.05, 0.0, 0.0])
    twin.reset(pose_2d=start)
    res = servo.run(twin, twin, s_goal)
    p = twin.pose_2d
    err_m = float(np.hypot(*(p[:2] - goal[:2])))
    err_deg = abs(math.degrees(wrap_angle(p[2] - goal[2])))
    print(f"1-DoF translation: {res.status} in {res.steps} steps, error {err_m * 100:.2f} cm, "
          f"{err_deg:.2f} deg")  # fmt: skip
    assert res.converged
    assert err_m < 0.02 and err_deg < 2.0
    assert np.all(np.abs(res.log["u"][:, 1]) == 0.0)  # only the matching input column


def test_axis_servo_rotation_takes_the_short_way_across_180(twin, idents):
    servo = AxisServo(idents["rotation"])
    start = np.array([R_START[0], R_START[1], math.radians(170.0)])
    goal = np.array([R_START[0], R_START[1], math.radians(-165.0)])  # 25° left, across ±180°
    twin.reset(pose_2d=goal)
    s_goal = servo.measure(twin.capture())
    twin.reset(pose_2d=start)
    res = servo.run(twin, twin, s_goal)
    p = twin.pose_2d
    turned = math.degrees(p[2] - start[2])
    err_deg = abs(math.degrees(wrap_angle(p[2] - goal[2])))
    err_m = float(np.hypot(*(_turning_point(p) - _turning_point(goal))))
    print(f"1-DoF rotation: {res.status} in {res.steps} steps, turned {turned:.1f} deg, error "
          f"{err_deg:.2f} deg, {err_m * 100:.2f} cm")  # fmt: skip
    assert res.converged
    assert 20 < turned < 30  # not the 335° detour the wrapped coordinate would suggest
    assert err_deg < 2.0 and err_m < 0.02
    assert np.all(np.abs(res.log["u"][:, 0]) == 0.0)


def test_axis_servo_rotation_relative_turn(twin, idents):
    servo = AxisServo(dataclasses.replace(idents["rotation"]))
    twin.reset(pose_2d=R_START)
    res = servo.run(twin, twin, math.radians(-120.0), relative=True)
    turned = math.degrees(twin.pose_2d[2] - R_START[2])
    assert res.converged and abs(turned + 120.0) < 2.0


def test_planar_goal_by_turn_drive_turn(twin, idents):
    servo = PlanarServo(idents["translation"], idents["rotation"])
    goal = np.array([0.12, 0.10, math.radians(-70.0)])
    twin.reset(pose_2d=goal)
    g = servo.goal_state(twin.capture())
    start = np.array([-0.15, -0.06, math.radians(30.0)])
    twin.reset(pose_2d=start)
    res = servo.run(twin, twin, g)
    p = twin.pose_2d
    err_m = float(np.hypot(*(p[:2] - goal[:2])))
    err_deg = abs(math.degrees(wrap_angle(p[2] - goal[2])))
    print(f"planar goal: {res.status}, segments {[(s['kind'], s['steps']) for s in res.segments]}"
          f", final error {err_m * 100:.2f} cm, {err_deg:.2f} deg")  # fmt: skip
    assert res.converged
    assert [s["kind"] for s in res.segments[:3]] == ["turn", "drive", "turn"]
    assert err_m < 0.02 and err_deg < 2.0


@pytest.mark.parametrize("kind", ["translation", "rotation"])
def test_analysis_lk_on_one_sequence(sequences, kind):
    frames, u, poses = sequences[kind]
    r = analyse_sequence(frames, "lk", AnalysisConfig(), kind=kind)
    assert r.active_dof == kind and r.rank1 and r.sigma_ratio > 10
    true_turn = math.degrees(poses[-1, 2] - poses[0, 2])
    true_travel = float(np.hypot(*(poses[-1, :2] - poses[0, :2])))
    assert r.cumulative_angle_deg[-1] == pytest.approx(true_turn, abs=1.5)
    # the keypoint centroid moves like the body centre up to the turn about the ICR
    assert np.linalg.norm(r.translation[-1]) == pytest.approx(true_travel, abs=0.01)
    assert r.quality > 10 and r.mean_inliers > 20 and np.all(r.ok)
    best = r.best_keypoints(6)
    assert len(best) == 6 and np.all(r.visible[:, best])
    if kind == "rotation":  # more than one turn, yet rank 1: the log's sign flips stay on the axis
        assert true_turn > 360 and r.ratio_r > 10


@pytest.mark.slow
def test_analysis_xfeat_rotref_on_a_short_rotation(sequences):
    frames, u, poses = sequences["rotation"]
    sub = frames[::3]  # 13 frames, ~31° apart: per-frame matching does not need small steps
    r = analyse_sequence(sub, "xfeat+rotref", AnalysisConfig(num_refs=12), kind="rotation")
    assert r.active_dof == "rotation" and r.sigma_ratio > 10
    # the final pose's heading (modulo a turn) against the twin's
    true = poses[::3][-1, 2] - poses[0, 2]
    est = math.radians(r.cumulative_angle_deg[-1])
    assert abs(math.degrees(wrap_angle(est - true))) < 3.0
