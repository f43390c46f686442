"""The chain servo's run: ``control.chain_servo`` inside the one-body loop's fault handling.

``servo_chain(model, actuator, observe, goal_keypoints)`` servos every joint of an identified
chain at keypoint level; ``servo_chain_oracle(world, q_goal)`` runs the same controller on the
world's true joint values with the true map (q̇ = u: M = I), for comparison.

Fault semantics: those of ``pipeline.loop.ServoLoop`` (measured without frames: ``source=None``):
a step in which no joint can be measured (e.g. the base hidden), or whose measurement leaves
the innovation gate (largest per-joint change from the prediction q + M u dt, translation
slots against ``gate_t_m``, rotation slots against ``gate_r_deg``), is untrusted: the whole
chain is stopped, every PD restarts when it resumes, and ``max_lost`` untrusted steps in a row
end the run "lost: ...". A link's own hiding holds only the joints that need its pose
(``ChainController``) and is logged as events ("joints [..] held: not measurable", "joints
[..] re-acquired"); it never stops the rest of the chain.

Measurements are filtered with a fixed gain (``measurement_gain`` β): a joint measured on
consecutive steps takes q_pred + β (q_meas − q_pred), q_pred = q + M u dt (exact measurements
and map leave it unchanged, as in the oracle).

Success on the true link poses (``chain_success``): strict (every link within 2 mm / 0.5° of
its goal pose, translation at the link box's centre) and CNS's rule (translation error < 10 %
of the start distance, rotation error < 10°).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from kpservo.control.chain_servo import ChainController, ChainEstimator, ChainServoConfig
from kpservo.identify.articulated import ArticulatedModel
from kpservo.pipeline.loop import InnovationGate, ServoLoop, ServoResult
from kpservo.sim.chain import forward_kinematics

# --------------------------------------------------------------------------------------------
# The policy of ServoLoop and the runs
# --------------------------------------------------------------------------------------------


class ChainPolicy:
    """``pipeline.loop.Policy`` of the chain servo: ``measure()`` -> (q (n_q,), measured (n_q,)
    bool) from the current state (keypoints, or the truth for the oracle)."""

    done_first = False

    def __init__(self, controller: ChainController, measure: Callable, q_goal: np.ndarray):
        self.ctl, self.measure = controller, measure
        self.num_inputs = controller.num_inputs
        self.q_goal = np.asarray(q_goal, float)
        self.q = np.full(controller.num_q, np.nan)
        self.ok = np.zeros(controller.num_q, bool)
        self.q_pred = self.q.copy()
        self._cand = None
        self._info: dict = {}

    def acquire(self, _frame=None) -> bool:
        q, ok = self.measure()
        self.q, self.ok = np.where(ok, q, np.nan), np.asarray(ok, bool)
        self.q_pred = self.q.copy()
        return bool(self.ok.any())

    def command(self):
        u, self._info = self.ctl.command(self.q, self.q_goal, self.ok)
        return u, self._info["done"]

    def predict(self, u, dt):
        self.q_pred = self.q + self.ctl.M @ np.asarray(u, float) * dt

    def track(self, _frame):
        q, ok = self.measure()
        self._cand = (np.where(ok, q, np.nan), np.asarray(ok, bool))
        before = self.ctl.joint_measured(self.ok) & self.ctl.active
        now = self.ctl.joint_measured(ok) & self.ctl.active
        notes = []
        if np.any(before & ~now):
            notes.append(f"joints {np.flatnonzero(before & ~now).tolist()} held: not measurable")
        if np.any(now & ~before):
            notes.append(f"joints {np.flatnonzero(now & ~before).tolist()} re-acquired")
        if not now.any():
            return "pose not ok: no joint measurable", "; ".join(notes) or None
        return None, "; ".join(notes) or None

    def innovation(self):
        q, ok = self._cand
        d = np.zeros(6)
        for c, s in zip(self.ctl.cols, self.ctl.slots, strict=True):
            both = ok[c] & self.ok[c]
            r = np.abs(q[c] - self.q_pred[c])
            t_part, r_part = r[both & (s < 3)], r[both & (s >= 3)]
            d[0] = max(d[0], t_part.max(initial=0.0))
            d[3] = max(d[3], r_part.max(initial=0.0))
        return d

    def reacquire(self, _frame):
        return False

    def accept(self):
        q, ok = self._cand
        both = ok & self.ok
        beta = self.ctl.cfg.measurement_gain
        self.q = np.where(both, self.q_pred + beta * (q - self.q_pred), q)
        self.ok = ok

    def restart(self):
        self.ctl.restart()

    def row(self, tracked: bool) -> dict:
        n = self.ctl.num_joints
        info = self._info or {}
        return {
            "q": self.q.copy(),
            "measured": self.ok.astype(float),
            "joint_measured": np.asarray(info.get("joint_measured", np.zeros(n)), float),
            "error_t": np.asarray(info.get("error_t", np.full(n, np.nan)), float),
            "error_r": np.asarray(info.get("error_r", np.full(n, np.nan)), float),
        }


def _run(policy: ChainPolicy, actuator, dt, cfg: ChainServoConfig, truth) -> ServoResult:
    gate = None
    if cfg.gate_t_m is not None or cfg.gate_r_deg is not None:
        gate = InnovationGate(cfg.gate_t_m, cfg.gate_r_deg)
    loop = ServoLoop(None, actuator, dt, max_lost=cfg.max_lost, gate=gate, truth=truth)
    start = None

    def acquire(frame):
        nonlocal start
        ok = policy.acquire(frame)
        start = policy.q.copy()
        return ok

    status, steps = loop.serve(acquire, lambda: loop.run(policy, cfg.max_steps))
    return loop.result(status, steps, start, policy.q_goal, policy.q.copy())


def servo_chain(
    model: ArticulatedModel,
    actuator,
    observe: Callable[[], tuple[np.ndarray, np.ndarray]],
    goal_keypoints: tuple[np.ndarray, np.ndarray],
    config: ChainServoConfig | None = None,
    *,
    dt: float,
    truth: Callable[[], dict] | None = None,
) -> ServoResult:
    """Servo every joint of ``model`` to the configuration seen in ``goal_keypoints``.

    actuator: ``apply(u, dt)`` / ``stop()`` (``ChainWorld``); observe: () -> (P (K, 3),
    visible (K,)) keypoints now, in the identification's order; goal_keypoints: (P, visible)
    at the goal. -> ``ServoResult`` (start/goal/final: stacked q; log: u, held, q, measured,
    joint_measured, error_t, error_r, ...). ValueError when the goal misses a link."""
    cfg = config or ChainServoConfig()
    est = ChainEstimator(model, cfg)
    q_goal = est.goal(*goal_keypoints)
    ctl = ChainController([(j.d_t, j.d_r) for j in model.joints], model.M, dt, cfg)

    def measure():
        q, ok, _ = est.estimate(*observe())
        return q, ok

    return _run(ChainPolicy(ctl, measure, q_goal), actuator, dt, cfg, truth)


def servo_chain_oracle(
    world, q_goal: np.ndarray, config: ChainServoConfig | None = None, *, truth=None
) -> ServoResult:
    """The same controller on the world's true joint values and the true map (q̇ = u)."""
    cfg = config or ChainServoConfig()
    types = world.config.joint_types
    dims = [(0, 1) if k == "revolute" else (1, 0) for k in types]
    ctl = ChainController(dims, np.eye(len(types)), world.config.dt_s, cfg)

    def measure():
        return world.joint_values(), np.ones(len(types), bool)

    return _run(ChainPolicy(ctl, measure, q_goal), world, world.config.dt_s, cfg, truth)


# --------------------------------------------------------------------------------------------
# Success on the true link poses
# --------------------------------------------------------------------------------------------


def link_errors(config, q: np.ndarray, q_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True pose error of every moving link (1..n) at joint values q against q_goal ->
    (translation (n,) metres, of the link box's centre; rotation (n,) degrees)."""
    a, b = forward_kinematics(config, q), forward_kinematics(config, q_goal)
    dt, dr = [], []
    for i in range(1, config.num_joints + 1):
        c = config.link_box(i)[0]
        dt.append(np.linalg.norm((a[i].R @ c + a[i].t) - (b[i].R @ c + b[i].t)))
        cos = (np.trace(np.asarray(a[i].R).T @ np.asarray(b[i].R)) - 1) / 2
        dr.append(math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0)))))
    return np.array(dt), np.array(dr)


def chain_success(config, q_start, q_final, q_goal, *, strict_t_m=0.002, strict_r_deg=0.5):
    """-> dict: strict (every link within ``strict_t_m`` / ``strict_r_deg`` of its goal pose),
    cns (CNS's rule on every link: final translation error < 10 % of its start distance, or
    within ``strict_t_m`` when it starts there, and rotation error < 10°), the errors."""
    et, er = link_errors(config, q_final, q_goal)
    st, _ = link_errors(config, q_start, q_goal)
    strict = bool(np.all(et <= strict_t_m) and np.all(er <= strict_r_deg))
    t_ok = np.where(st > strict_t_m, et < 0.1 * st, et <= strict_t_m)
    cns = bool(np.all(t_ok) and np.all(er < 10.0))
    return {"strict": strict, "cns": cns, "err_t_mm": (et * 1e3).tolist(),
            "err_r_deg": er.tolist(), "start_dist_mm": (st * 1e3).tolist()}  # fmt: skip
