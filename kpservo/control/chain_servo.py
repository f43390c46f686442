"""Measurement and control of every joint of an identified chain (articulated mechanisms, item 4).

The paper's decoupled PD (Section II-B), u = M⁻¹ (K_p e + K_d ė) / dt, on the stacked
configuration q of ``identify.articulated.identify_articulated`` (one or more columns a joint,
q̇ = M u with M (n_q, m)). The servo loop around it is ``pipeline.chain_servo``.

Measurement (``ChainEstimator``): each tree node's pose relative to the identification's frame 0
is a robust Kabsch fit (``geometry.ransac_kabsch``, vmapped over the nodes) of its group's
frame-0 points (``Segmentation.points0``) to their current observation, refined on the inliers
by weighted least squares with the ray-aligned noise of the observation (``_refine``); a node
with fewer than ``min_points`` visible members (or a failed fit) is not measured. A joint's q
is its identification's own map, ``space.trim(space.to_config(G_p⁻¹ G_c))`` on the relative
pose of its parent and child nodes (``articulated.relative_poses``), so it is measured when
both nodes are. The goal q* is the same map on a goal observation (the median over its
frames); a goal in which some node cannot be measured is a ``ValueError`` naming the node.

Control (``ChainController``): one ``control.pd`` controller per joint, in the (6,) layout with
the joint's active mask (``ConfigSpace.pad``; identity map, so its output is the wanted q̇ of the
joint), vmapped over the joints; the wanted q̇ is then turned into commands by least squares on
M. Each input belongs to the joint it drives most (largest ‖M[cols of j, k]‖). A joint that
is not measured this step *holds*: its own inputs are zero, its wanted q̇ is zero (the other
inputs are solved so as not to move it), its PD is not stepped, and it restarts (``pd_restart``:
no derivative kick) when measured again. A hidden link thus holds the joint into it and the
joints out of it (their q needs its pose) while the rest of the chain goes on. Convergence:
every joint measured and inside the tolerances (translation slots ``tol_t_m``, rotation slots
``tol_r_deg``, norms per joint) for ``hold_steps`` steps in a row; u is zero from then on.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.control.pd import make_pd_controller, pd_init, pd_restart, pd_step
from kpservo.control.settings import PAPER_KD, PAPER_KP
from kpservo.geometry import so3
from kpservo.geometry.ransac import ransac_kabsch
from kpservo.identify.articulated import ArticulatedModel, relative_poses


@dataclasses.dataclass(frozen=True)
class ChainServoConfig:
    """Settings of the chain servo (plain values).

    Attributes:
        kp, kd: per-step PD gains (the paper's 0.2, 0.3; ``control.pd``).
        derivative_alpha: low-pass of ė in [0, 1) (the batch loop's 0.3).
        tol_t_m, tol_r_deg: per-joint tolerances on the error the loop sees (norm of the
            joint's translation / rotation slots).
        hold_steps: consecutive in-tolerance steps of every joint before ``done``.
        max_steps: give up after this many steps.
        max_lost: consecutive untrusted steps (no joint measurable, gate) before "lost".
        u_max: per-input limit (rad/s or m/s), None for none.
        gate_t_m, gate_r_deg: innovation gate (None: no check of that part).
        min_points: fewest visible members of a node for its pose (the paper trusts 6).
        num_hypotheses: RANSAC samples per node and step.
        depth_sigma_rel, lateral_sigma_m: the keypoints' noise, for the RANSAC inlier distance
            (as ``identify.segment``: 3.5 √2 σ z + 3 σ_lat at the median depth).
        ray_refine: refine each node's RANSAC pose on its inliers by weighted least squares
            with the observation's ray-aligned covariance (``_refine``: depth
            ``depth_sigma_rel``, ``pixel_sigma`` px at ``focal_px``) plus ``reference_sigma_m``
            isotropic for the frame-0 points; depth noise along the ray (1 % at 1.2 m: 12 mm,
            against 1.2 mm across it) dominates a plain Kabsch fit.
        reference_sigma_m: noise of the identification's frame-0 points (medians over the
            sequence), metres.
        measurement_gain: β of the fixed-gain filter of q: a joint measured on consecutive
            steps takes q_pred + β (q_meas − q_pred), q_pred = q + M u dt (1: the raw
            measurement; exact measurements and map leave it unchanged, e.g. the oracle).
        seed: base of the RANSAC keys.
    """

    kp: float = PAPER_KP
    kd: float = PAPER_KD
    derivative_alpha: float = 0.3
    tol_t_m: float = 0.002
    tol_r_deg: float = 0.3
    hold_steps: int = 3
    max_steps: int = 300
    max_lost: int = 10
    u_max: float | None = None
    gate_t_m: float | None = 0.05
    gate_r_deg: float | None = 20.0
    min_points: int = 6
    num_hypotheses: int = 64
    depth_sigma_rel: float = 0.01
    lateral_sigma_m: float = 0.002
    ray_refine: bool = True
    reference_sigma_m: float = 0.001
    pixel_sigma: float = 0.5
    focal_px: float = 483.0  # the chain worlds' 400 px at 45° vertical field of view
    measurement_gain: float = 0.15
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.kp > 0 and self.kd >= 0 and math.isfinite(self.kp + self.kd)):
            raise ValueError(f"need kp > 0 and kd >= 0 finite, got kp={self.kp}, kd={self.kd}")
        if not 0 <= self.derivative_alpha < 1:
            raise ValueError(f"derivative_alpha must lie in [0, 1), got {self.derivative_alpha}")
        if not (self.tol_t_m > 0 and self.tol_r_deg > 0):
            raise ValueError("tolerances must be positive")
        if self.hold_steps < 1 or self.max_steps < 1 or self.max_lost < 0:
            raise ValueError("need hold_steps >= 1, max_steps >= 1, max_lost >= 0")
        if self.u_max is not None and not self.u_max > 0:
            raise ValueError(f"u_max must be positive or None, got {self.u_max}")
        if self.min_points < 3:
            raise ValueError(f"min_points must be >= 3 (a pose needs 3), got {self.min_points}")
        if self.num_hypotheses < 1:
            raise ValueError("num_hypotheses must be >= 1")
        if not 0 < self.measurement_gain <= 1:
            raise ValueError(f"measurement_gain must lie in (0, 1], got {self.measurement_gain}")


# --------------------------------------------------------------------------------------------
# Measurement: node poses from keypoints, q from node poses
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames="num_hypotheses")
def _fit_nodes(keys, X, Q, valid, threshold, min_inliers, num_hypotheses):
    def one(key, x, q, v):
        res = ransac_kabsch(
            key, x, q, v, num_hypotheses=num_hypotheses, threshold=threshold,
            min_inliers=min_inliers,
        )  # fmt: skip
        return res.pose.R, res.pose.t, res.ok, res.inliers

    return jax.vmap(one)(keys, X, Q, valid)


def _refine(R, t, X, Q, w, cfg: ChainServoConfig, iterations: int = 4):
    """Gauss–Newton on q_i ≈ R x_i + t with the fixed covariance of each observation,
    Σ_i = σ_∥² d dᵀ + σ_⊥² (I − d dᵀ) + σ_ref² I (d its ray, σ_∥ = depth_sigma_rel ‖q‖,
    σ_⊥ = pixel_sigma z / focal_px). Batched over nodes: R (G, 3, 3), t (G, 3), X, Q (G, W, 3),
    w (G, W) weights (inliers) -> R, t. Σ does not depend on the pose, so this is a fixed
    weighted least squares (the update on the left about the weighted centroid)."""
    r = np.linalg.norm(Q, axis=-1, keepdims=True)
    d = Q / np.maximum(r, 1e-9)
    s_par2 = (cfg.depth_sigma_rel * r[..., 0]) ** 2 + cfg.reference_sigma_m**2
    s_perp2 = (cfg.pixel_sigma * Q[..., 2] / cfg.focal_px) ** 2 + cfg.reference_sigma_m**2
    s_par2, s_perp2 = np.maximum(s_par2, 1e-12), np.maximum(s_perp2, 1e-12)
    dd = d[..., :, None] * d[..., None, :]
    W = dd / s_par2[..., None, None] + (np.eye(3) - dd) / s_perp2[..., None, None]
    W = W * w[..., None, None]
    for _ in range(iterations):
        Y = np.einsum("gab,gnb->gna", R, X) + t[:, None]
        c = np.sum(Y * w[..., None], 1) / np.maximum(w.sum(1), 1e-12)[:, None]
        e = Q - Y
        eye = np.broadcast_to(np.eye(3), Y.shape + (3,))
        J = np.concatenate([-so3_hat_batch(Y - c[:, None]), eye], -1)
        H = np.einsum("gnai,gnab,gnbj->gij", J, W, J) + 1e-9 * np.eye(6)
        b = np.einsum("gnai,gnab,gnb->gi", J, W, e)
        delta = np.linalg.solve(H, b[..., None])[..., 0]
        dR = np.array([so3.axis_angle_matrix(v / np.linalg.norm(v), np.linalg.norm(v))
                       if np.linalg.norm(v) > 0 else np.eye(3) for v in delta[:, :3]])  # fmt: skip
        R = np.einsum("gab,gbc->gac", dR, R)
        t = np.einsum("gab,gb->ga", dR, t - c) + c + delta[:, 3:]
    return R, t


def so3_hat_batch(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]×."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)  # fmt: skip


@jax.jit
def _joint_q(space, R, t):
    return space.to_config(R, t)


class ChainEstimator:
    """Node poses and stacked q of an ``ArticulatedModel`` from one keypoint observation
    (module docstring). ``estimate(P (K, 3), visible (K,))`` -> (q (n_q,) NaN where not
    measured, measured (n_q,) bool, node_ok (G,) bool)."""

    def __init__(self, model: ArticulatedModel, config: ChainServoConfig | None = None) -> None:
        self.model = model
        self.cfg = config or ChainServoConfig()
        seg = model.segmentation
        self.labels = np.asarray(seg.labels)
        self.num_keypoints = len(self.labels)
        self.node_group = np.asarray(model.node_group)
        self.members = [np.flatnonzero(self.labels == g) if g >= 0 else np.zeros(0, int)
                        for g in self.node_group]  # fmt: skip
        width = max(3, max(len(m) for m in self.members))
        G = len(self.node_group)
        self.index = np.zeros((G, width), int)
        self.slot_ok = np.zeros((G, width), bool)
        for g, m in enumerate(self.members):
            self.index[g, : len(m)] = m
            self.slot_ok[g, : len(m)] = True
        X0 = np.asarray(seg.points0, float)[self.index]
        self.slot_ok &= np.all(np.isfinite(X0), axis=-1)
        self.X0 = np.where(self.slot_ok[..., None], X0, 0.0)
        self.joint_cols = []
        start = 0
        for j in model.joints:
            self.joint_cols.append(np.arange(start, start + j.d_t + j.d_r))
            start += j.d_t + j.d_r
        self.num_q = start
        self.calls = 0

    def node_poses(self, P: np.ndarray, visible: np.ndarray):
        """-> R (G, 3, 3), t (G, 3) (p = R p_0 + t; identity for the camera node), ok (G,),
        count (G,) visible members of each node."""
        cfg = self.cfg
        P = np.asarray(P, float)
        visible = np.asarray(visible, bool)
        if P.shape != (self.num_keypoints, 3) or visible.shape != (self.num_keypoints,):
            raise ValueError(
                f"keypoints must be P ({self.num_keypoints}, 3) and visible "
                f"({self.num_keypoints},) like the identification, got {P.shape}, {visible.shape}"
            )
        visible = visible & np.all(np.isfinite(P), axis=1)
        Q = np.nan_to_num(P)[self.index]
        valid = self.slot_ok & visible[self.index]
        count = valid.sum(1)
        z = np.median(P[visible, 2]) if visible.any() else 1.0
        thr = 3.5 * math.sqrt(2.0) * cfg.depth_sigma_rel * z + 3 * cfg.lateral_sigma_m
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), self.calls),
                                len(self.node_group))  # fmt: skip
        self.calls += 1
        R, t, ok, inl = _fit_nodes(
            keys, jnp.asarray(self.X0, jnp.float32), jnp.asarray(Q, jnp.float32),
            jnp.asarray(valid), jnp.float32(thr), cfg.min_points, cfg.num_hypotheses,
        )  # fmt: skip
        R, t = np.array(R, float), np.array(t, float)
        ok = np.array(ok) & (count >= cfg.min_points)
        if cfg.ray_refine:
            w = (np.asarray(inl) & valid).astype(float) * ok[:, None]
            R, t = _refine(R, t, self.X0, Q, w, cfg)
        cam = self.node_group < 0
        R[cam], t[cam], ok[cam] = np.eye(3), 0.0, True
        return R, t, ok, count

    def estimate(self, P: np.ndarray, visible: np.ndarray):
        R, t, ok, _ = self.node_poses(P, visible)
        return self._q(R, t, ok) + (ok,)

    def _q(self, R, t, ok):
        q = np.full(self.num_q, np.nan)
        measured = np.zeros(self.num_q, bool)
        for j, cols in zip(self.model.joints, self.joint_cols, strict=True):
            if not (ok[j.parent] and ok[j.child]) or len(cols) == 0:
                continue
            Rr, tr = relative_poses(R[j.parent][None], t[j.parent][None], R[j.child][None],
                                    t[j.child][None])  # fmt: skip
            q6 = _joint_q(j.space, jnp.asarray(Rr[0]), jnp.asarray(tr[0]))
            q[cols] = np.asarray(j.space.trim(q6), float)
            measured[cols] = True
        return q, measured

    def goal(self, P: np.ndarray, visible: np.ndarray) -> np.ndarray:
        """q* (n_q,) from a goal observation, P (K, 3) and visible (K,), or several frames of
        the still goal scene, (F, K, 3) and (F, K) (the median of their q). ValueError when
        some node cannot be measured in a frame."""
        P, visible = np.asarray(P, float), np.asarray(visible, bool)
        if P.ndim == 2:
            P, visible = P[None], visible[None]
        qs = []
        for f in range(P.shape[0]):
            R, t, ok, count = self.node_poses(P[f], visible[f])
            bad = np.flatnonzero(~ok)
            if len(bad):
                why = ", ".join(
                    f"node {g} (group {self.node_group[g]}): {count[g]} visible keypoints"
                    for g in bad
                )
                raise ValueError(
                    f"goal observation (frame {f}): cannot estimate the pose of {why} (a link "
                    f"needs at least {self.cfg.min_points} visible keypoints and a robust fit); "
                    "every link must be seen at the goal"
                )
            qs.append(self._q(R, t, ok)[0])
        return np.median(np.array(qs), axis=0)


# --------------------------------------------------------------------------------------------
# Control: per-joint decoupled PD, commands by least squares on M
# --------------------------------------------------------------------------------------------


def _slots(d_t: int, d_r: int) -> np.ndarray:
    """Slots of ``ConfigSpace.pad``'s (6,) layout of a joint's columns (trim order)."""
    return np.array(list(range(d_t)) + [3 + i for i in range(d_r)], int)


_pd_steps = jax.jit(jax.vmap(pd_step))


class ChainController:
    """Per-joint PD with holds (module docstring).

    Args:
        joint_dims: [(d_t, d_r)] per joint; its columns of q are consecutive (t first).
        M: (n_q, m) input map of q̇ = M u. dt: control interval, seconds.
    """

    def __init__(self, joint_dims, M, dt: float, config: ChainServoConfig | None = None):
        cfg = self.cfg = config or ChainServoConfig()
        self.M = np.atleast_2d(np.asarray(M, float))
        self.dt = float(dt)
        self.slots, self.cols, start = [], [], 0
        for d_t, d_r in joint_dims:
            self.slots.append(_slots(d_t, d_r))
            self.cols.append(np.arange(start, start + d_t + d_r))
            start += d_t + d_r
        if self.M.shape[0] != start:
            raise ValueError(f"M has {self.M.shape[0]} rows for {start} configuration columns")
        self.num_joints, self.num_q, self.num_inputs = len(self.slots), start, self.M.shape[1]
        params = []
        for s in self.slots:
            mask = np.zeros(6, bool)
            mask[s] = True
            params.append(make_pd_controller(
                jnp.eye(6), self.dt, mask=jnp.asarray(mask), kp=cfg.kp, kd=cfg.kd,
                derivative_alpha=cfg.derivative_alpha, tol_t=cfg.tol_t_m,
                tol_r=math.radians(cfg.tol_r_deg), hold_steps=1, run_forever=True,
            ))  # fmt: skip
        self.params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *params)
        self.state = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *map(pd_init, params))
        # each input belongs to the joint it drives most
        drive = np.array([np.linalg.norm(self.M[c], axis=0) for c in self.cols]).reshape(
            self.num_joints, self.num_inputs
        )
        self.owner = np.argmax(drive, axis=0) if self.num_joints else np.zeros(0, int)
        self.active = np.array([len(c) > 0 for c in self.cols], bool)
        self.was_measured = np.zeros(self.num_joints, bool)
        self.count = 0
        self.done = False

    def joint_measured(self, measured_cols: np.ndarray) -> np.ndarray:
        """(n_q,) bool per column -> (n_joints,) bool: every column of the joint measured."""
        return np.array([bool(np.all(measured_cols[c])) for c in self.cols], bool)

    def restart(self) -> None:
        """Forget every joint's derivative history (after steps the controller did not see)."""
        self.state = pd_restart(self.state)
        self.count = 0

    def command(self, q: np.ndarray, q_goal: np.ndarray, measured_cols: np.ndarray):
        """One step on the last trusted q (n_q,) -> (u (m,), info dict). Joints not measured
        hold (module docstring)."""
        meas = self.joint_measured(np.asarray(measured_cols, bool)) & self.active
        J = self.num_joints
        Q, G = np.zeros((J, 6)), np.zeros((J, 6))
        for j in range(J):
            if meas[j]:
                Q[j, self.slots[j]] = q[self.cols[j]]
                G[j, self.slots[j]] = q_goal[self.cols[j]]
        fresh = jnp.asarray(meas & ~self.was_measured)
        st = self.state
        restarted = pd_restart(st)
        st = jax.tree_util.tree_map(
            lambda a, b: jnp.where(fresh.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), restarted, st
        )
        v6, new, info = _pd_steps(self.params, st, jnp.asarray(Q), jnp.asarray(G))
        keep = jnp.asarray(meas)
        self.state = jax.tree_util.tree_map(
            lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, st
        )
        self.was_measured = meas
        v6 = np.asarray(v6, float)
        within = np.asarray(info.within_tolerance) | ~self.active
        v = np.zeros(self.num_q)
        for j in range(J):
            if meas[j]:
                v[self.cols[j]] = v6[j, self.slots[j]]
        all_in = bool(np.all(meas | ~self.active) and np.all(within))
        self.count = self.count + 1 if all_in else 0
        self.done = self.done or self.count >= self.cfg.hold_steps
        u = np.zeros(self.num_inputs)
        free = meas[self.owner] if self.num_inputs else np.zeros(0, bool)
        if not self.done and free.any():
            u[free] = np.linalg.lstsq(self.M[:, free], v, rcond=None)[0]
        if self.cfg.u_max is not None:
            u = np.clip(u, -self.cfg.u_max, self.cfg.u_max)
        err = np.asarray(info.error, float)
        return u, {
            "joint_measured": meas,
            "joint_within": within & meas,
            "error_t": np.where(meas, np.linalg.norm(err[:, :3], axis=1), np.nan),
            "error_r": np.where(meas, np.linalg.norm(err[:, 3:], axis=1), np.nan),
            "done": self.done,
        }
