"""RVR pipeline pieces without rendering: excitation, planning, planar state, safety, e-stop."""

from __future__ import annotations

import io
import math
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.geometry.se2 import integrate as integrate_se2
from kpservo.geometry.se2 import wrap_angle
from kpservo.hardware.safety import EStop, SafeActuator, SafetyStop
from kpservo.pipeline.rvr import (
    ExcitationConfig,
    PlanarModel,
    infer_kind,
    plan_turn_drive_turn,
)
from kpservo.sim.rvr import RVRTwin, RVRTwinConfig, body_velocity


def test_excitation_matches_the_paper():
    u = ExcitationConfig("translation").commands()
    assert u.shape == (16, 2) and np.all(u[:, 1] == 0) and np.all(u[:, 0] == 0.3)
    r = ExcitationConfig("rotation", turns=1.05).commands()
    assert r.shape == (36, 2) and np.all(r[:, 0] == 0)
    # slightly more than one full turn over T = 36 at dt = 0.1 s
    assert np.sum(r[:, 1]) * 0.1 == pytest.approx(2 * math.pi * 1.05)
    back = ExcitationConfig("rotation", reverse=True).commands()
    assert np.all(back[:, 1] < 0)
    assert infer_kind(u) == "translation" and infer_kind(r) == "rotation"


@pytest.mark.parametrize(
    "kw", [dict(kind="spin"), dict(steps=2), dict(linear_m_s=0.0), dict(dt_s=-1.0)]
)
def test_excitation_rejects_bad_settings(kw):
    with pytest.raises(ValueError):
        ExcitationConfig(**kw)


def test_infer_kind_errors():
    with pytest.raises(ValueError, match="zero"):
        infer_kind(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"\(T, 2\)"):
        infer_kind(np.zeros((5, 3)))


def test_wrap_angle():
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all((w > -math.pi) & (w <= math.pi + 1e-12))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def _fly(plan, start):
    """Execute a plan exactly on a unicycle: (x, y, heading)."""
    x, y, th = start
    for seg in plan:
        if seg.kind == "turn":
            th = seg.target
        else:
            x, y = x + seg.target * math.cos(th), y + seg.target * math.sin(th)
    return np.array([x, y, th])


@pytest.mark.parametrize("reverse", [True, False])
def test_turn_drive_turn_reaches_random_goals(reverse):
    rng = np.random.default_rng(0)
    for _ in range(200):
        start = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)]
        goal = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)]
        plan = plan_turn_drive_turn(start, goal, allow_reverse=reverse)
        assert [s.kind for s in plan] == ["turn", "drive", "turn"]
        end = _fly(plan, start)
        np.testing.assert_allclose(end[:2], goal[:2], atol=1e-9)
        assert abs(wrap_angle(end[2] - goal[2])) < 1e-9
        first = abs(wrap_angle(plan[0].target - start[2]))
        if reverse:
            assert first <= math.pi / 2 + 1e-9  # never more than a quarter turn to face it
        else:
            assert plan[1].target > 0


def test_turn_drive_turn_near_goal_is_one_turn():
    plan = plan_turn_drive_turn(np.array([0.0, 0.0, 0.0]), np.array([0.004, 0.0, 1.0]))
    assert len(plan) == 1 and plan[0].kind == "turn" and plan[0].target == pytest.approx(1.0)


def test_planar_model_state_on_an_analytic_scene():
    """Camera looking down from 1 m: the floor normal is -z_cam; body turning about a pivot."""
    n = np.array([0.0, 0.0, -1.0])  # CCW seen from above, in the camera frame
    f = np.array([1.0, 0.0, 0.0])
    pivot = np.array([0.1, -0.05, 0.9])
    m = PlanarModel(n, f, np.cross(n, f), pivot, 1.0, 1.0)
    np.testing.assert_allclose(m.left, [0, -1, 0])  # world left (+y_W) is -y_cam
    for psi, dx, dy in [(0.3, 0.1, 0.0), (-2.5, -0.2, 0.15), (3.0, 0.0, -0.3)]:
        R = Rotation.from_rotvec(psi * n).as_matrix()
        # rotate about the pivot, then move the pivot by dx forward, dy left
        t = pivot - R @ pivot + dx * f + dy * m.left
        np.testing.assert_allclose(m.state(R, t), [dx, dy, psi], atol=1e-12)


def test_twin_rotation_gain_and_pivot_are_what_the_planar_model_assumes():
    """Independent check of the quantities the servo identifies: on the twin, heading rate =
    (1 − slip)·ω and straight speed = (1 − slip)·v, whatever the track asymmetry."""
    cfg = RVRTwinConfig(slip=0.05, track_asymmetry=0.02)
    tw_v = body_velocity(np.array([0.3, 0.0]), cfg)
    tw_w = body_velocity(np.array([0.0, 1.2]), cfg)
    assert tw_v[0] == pytest.approx(0.95 * 0.3)
    assert tw_w[2] == pytest.approx(0.95 * 1.2)
    p = integrate_se2(np.zeros(3), tw_w, 1.0)
    assert p[2] == pytest.approx(0.95 * 1.2)


class _Recorder:
    num_inputs = 2

    def __init__(self):
        self.applied, self.stops = [], 0

    def apply(self, u, dt):
        self.applied.append(np.asarray(u).copy())

    def stop(self):
        self.stops += 1


def test_safe_actuator_clips_and_passes_through():
    rec = _Recorder()
    act = SafeActuator(rec, max_linear_m_s=0.3, max_angular_rad_s=1.0)
    act.apply(np.array([0.1, -0.5]), 0.1)
    with pytest.warns(RuntimeWarning, match="clipped"):
        act.apply(np.array([0.9, -3.0]), 0.1)
    np.testing.assert_allclose(rec.applied[0], [0.1, -0.5])
    np.testing.assert_allclose(rec.applied[1], [0.3, -1.0])
    assert act.clipped == 1 and rec.stops == 0


def test_safe_actuator_stops_on_every_violation():
    rec = _Recorder()
    clock = [0.0]
    est = EStop()
    where = [None]
    act = SafeActuator(rec, max_linear_m_s=0.3, max_angular_rad_s=1.0, max_duration_s=1.0,
                       workspace=lambda: where[0], estop=est, clock=lambda: clock[0])  # fmt: skip
    act.apply(np.zeros(2), 0.1)
    clock[0] = 1.5
    with pytest.raises(SafetyStop, match="duration"):
        act.apply(np.zeros(2), 0.1)
    assert rec.stops == 1
    clock[0] = 0.5
    with pytest.raises(SafetyStop, match="finite"):
        act.apply(np.array([np.nan, 0.0]), 0.1)
    where[0] = "left the view"
    with pytest.raises(SafetyStop, match="workspace: left the view"):
        act.apply(np.zeros(2), 0.1)
    est.trigger("operator")
    with pytest.raises(SafetyStop, match="operator"):
        act.apply(np.zeros(2), 0.1)
    assert rec.stops == 4
    with pytest.raises(ValueError, match="max_linear"):
        SafeActuator(rec, max_linear_m_s=0.0, max_angular_rad_s=1.0)


@pytest.mark.parametrize("text, fires", [("abc q", True), ("xyz ", True), ("hello", False)])
def test_estop_key_listener(text, fires):
    est = EStop()
    th = est.listen(io.StringIO(text))
    th.join(2.0)
    assert est.triggered is fires
    if fires:
        assert "e-stop key" in est.reason


def test_safe_actuator_with_the_twin_workspace():
    with RVRTwin(RVRTwinConfig()) as twin:
        twin.reset(pose_2d=np.array([0.4, 0.0, 0.0]))
        act = SafeActuator(
            twin, max_linear_m_s=0.5, max_angular_rad_s=2.0,
            workspace=lambda: None if twin.in_view(4) else "out of view", clock=lambda: twin.time,
        )  # fmt: skip
        t0 = time.perf_counter()
        with pytest.raises(SafetyStop, match="out of view"):
            for _ in range(50):
                act.apply(np.array([0.5, 0.0]), 0.1)
        assert time.perf_counter() - t0 < 30
        assert not twin.in_view(4) and twin.pose_2d[0] < 0.4 + 0.05 * 50


def test_scalar_pd_and_config_of_are_the_jax_core_on_numpy():
    """The servo's per-step control (NumPy in, one device_get out) gives the jitted core's
    values: config_of = ConfigSpace.to_config, _ScalarPD = pd_step on the slot, step by step
    (derivative state included)."""
    import jax.numpy as jnp

    from kpservo.control.pd import pd_step
    from kpservo.identify import discover_config_space
    from kpservo.pipeline.rvr.axis import AxisServoConfig, _ScalarPD, config_of

    th = np.linspace(0.0, 1.2, 20)
    R = Rotation.from_rotvec(np.outer(th, [0.0, 0.0, 1.0])).as_matrix().astype(np.float32)
    t = np.stack([0.01 * th, -0.02 * th, np.zeros_like(th)], 1).astype(np.float32)
    space = discover_config_space(jnp.asarray(R), jnp.asarray(t))
    for k in (0, 7, 19):
        np.testing.assert_allclose(
            config_of(space, R[k].astype(np.float64), t[k]),
            np.asarray(space.to_config(jnp.asarray(R[k]), jnp.asarray(t[k]))),
            atol=1e-6,
        )
    pd = _ScalarPD("rotation", 0.97, 0.1, AxisServoConfig())
    params, state = pd.params, pd.state
    for s in (0.0, 0.1, 0.25, 0.3):
        u, info = pd(s, 1.0)
        q = jnp.zeros(6).at[pd.slot].set(s)
        u6, state, ref = pd_step(params, state, q, jnp.zeros(6).at[pd.slot].set(1.0))
        assert u[pd.col] == pytest.approx(float(u6[pd.slot]), rel=1e-6)
        assert bool(info.done) == bool(ref.done) and isinstance(info.error, np.ndarray)
