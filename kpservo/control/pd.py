"""Decoupled PD control in the identified configuration space (paper Section II-B).

    u_k = M⁻¹ (K_p e_k + K_d ė_k) / dt,     e_k = q* − q_k  (per configuration coordinate)

Gains are **per control step** and dimensionless: on the kinematic plant
``q_{k+1} = q_k + dt · M u_k`` the loop becomes ``Δq_k = K_p e_k + K_d ė_k`` whatever dt and
M are, so the paper's kp = 0.2, kd = 0.3 mean the same thing at any rate. ``ė_k`` is the
per-step change of the error taken on the measurement (``−(q_k − q_{k−1})``, no kick when the
goal jumps), low-pass filtered ``ė_k = α ė_{k−1} + (1 − α) Δe_k``. With kp = 0.2, kd = 0.3 the
closed-loop poles on the kinematic plant are {0.852, −0.352} for α = 0 and {0.855, 0.035, 0}
for the default α = 0.3 (filtering removes the alternating mode), so the error falls by ≈ 15 %
a step.

The rotation entries of q are already a chart (projected axis-angle), so the error is a plain
difference of coordinates, like the paper. Everything is in the fixed (6,) layout with an
active mask, so ``pd_step`` vmaps across worlds that discovered different dimensions: the
masked input map ``M`` (6, 6) has identity on inactive diagonal entries (see
``kpservo.identify.fit_input_map_masked``) and inactive entries of e, u stay 0.
"""

from __future__ import annotations

import math
from typing import Literal

import jax.numpy as jnp

from kpservo._struct import pytree_dataclass, static_field
from kpservo.control.settings import BATCH_SERVO
from kpservo.geometry.smallmat import matvec

_DEFAULTS = BATCH_SERVO  # the one home of the controller's defaults (control.settings)

Saturation = Literal["clip", "scale"]


@pytree_dataclass
class PDController:
    """Parameters of the decoupled PD controller (a pytree; vmap over worlds).

    Attributes:
        M_inv: (6, 6) inverse input map (input units per q unit per second).
        mask: (6,) bool, active configuration entries [q_t (3); q_r (3)].
        kp: (6,) proportional gain per step (dimensionless).
        kd: (6,) derivative gain per step (dimensionless).
        dt: () control interval, seconds.
        alpha: () derivative low-pass coefficient in [0, 1): 0 = no filtering.
        u_max: (6,) per-actuator magnitude limit (input units); inf = none.
        tol_t: () translation tolerance, metres (norm of the active q_t error).
        tol_r: () rotation tolerance, radians (norm of the active q_r error).
        hold_steps: () int32, consecutive in-tolerance steps before ``done``.
        run_forever: () bool, stabilisation mode: never ``done``, control never stops.
        saturation: "clip" (each actuator clipped; default) or "scale" (the whole u scaled
            down uniformly so the direction is kept) — static.
    """

    M_inv: jnp.ndarray
    mask: jnp.ndarray
    kp: jnp.ndarray
    kd: jnp.ndarray
    dt: jnp.ndarray
    alpha: jnp.ndarray
    u_max: jnp.ndarray
    tol_t: jnp.ndarray
    tol_r: jnp.ndarray
    hold_steps: jnp.ndarray
    run_forever: jnp.ndarray
    saturation: str = static_field(default="clip")


@pytree_dataclass
class PDState:
    """Controller memory.

    Attributes:
        prev_q: (6,) last measured configuration.
        deriv: (6,) filtered per-step error change ė (q units per step).
        count: () int32, consecutive in-tolerance steps so far.
        done: () bool, converged (latched; never set in stabilisation mode).
        started: () bool, False until the first measurement (ė = 0 on that step).
        steps: () int32, steps taken.
    """

    prev_q: jnp.ndarray
    deriv: jnp.ndarray
    count: jnp.ndarray
    done: jnp.ndarray
    started: jnp.ndarray
    steps: jnp.ndarray


@pytree_dataclass
class PDInfo:
    """Per-step diagnostics (every key exists from the first step on).

    Attributes:
        error: (6,) e = q* − q on active entries (m, rad).
        error_t: () ‖e_t‖, metres.  error_r: () ‖e_r‖, radians.
        within_tolerance: () bool, this step's error is inside both tolerances.
        done: () bool, converged (held for hold_steps); u is 0 from then on.
        saturated: () bool, the limit was hit on some actuator this step.
        dq_desired: (6,) K_p e + K_d ė, the commanded configuration step (m, rad per step).
    """

    error: jnp.ndarray
    error_t: jnp.ndarray
    error_r: jnp.ndarray
    within_tolerance: jnp.ndarray
    done: jnp.ndarray
    saturated: jnp.ndarray
    dq_desired: jnp.ndarray


def _vec6(x, name, dtype) -> jnp.ndarray:
    x = jnp.asarray(x, dtype)
    if x.ndim == 0:
        return jnp.full(6, x)
    if x.shape != (6,):
        raise ValueError(f"{name} must be a scalar or (6,), got {x.shape}")
    return x


def make_pd_controller(
    M: jnp.ndarray,
    dt: float,
    *,
    mask: jnp.ndarray | None = None,
    d_t: int | None = None,
    kp=_DEFAULTS.kp,
    kd=_DEFAULTS.kd,
    derivative_alpha: float = _DEFAULTS.derivative_alpha,
    u_max=jnp.inf,
    saturation: Saturation = "clip",
    tol_t: float = _DEFAULTS.tol_t_m,
    tol_r: float = math.radians(_DEFAULTS.tol_r_deg),
    hold_steps: int = _DEFAULTS.hold_steps,
    run_forever: bool = False,
) -> PDController:
    """Build controller parameters (outside jit, or under vmap with a (6, 6) M and a mask).

    Args:
        M: (6, 6) input map in the masked layout with ``mask`` (6,) bool (default all active),
            or a concrete (d, d) map with ``d_t`` translational entries first (embedded here).
        dt: control interval, seconds.
        kp, kd: per-step gains, scalar or (6,) per configuration entry (paper: 0.2, 0.3).
        derivative_alpha: low-pass coefficient of ė in [0, 1).
        u_max: per-actuator limit, scalar or (6,) in the slots of u (inf = none).
        saturation: "clip" or "scale".
        tol_t, tol_r: convergence tolerances (metres, radians) held for ``hold_steps`` steps.
        run_forever: stabilisation mode (never done).
    """
    M = jnp.asarray(M)
    dtype = jnp.result_type(M.dtype, jnp.float32)
    M = M.astype(dtype)
    if M.shape != (6, 6):
        if M.ndim != 2 or M.shape[0] != M.shape[1] or d_t is None:
            raise ValueError(
                f"M must be (6, 6) with a mask, or square (d, d) with d_t given; got {M.shape}"
            )
        from kpservo.identify.inputmap import embed_input_map

        d = M.shape[0]
        if not 0 <= d_t <= 3 or not 0 <= d - d_t <= 3:
            raise ValueError(f"d_t={d_t} incompatible with M of shape {M.shape}")
        M = embed_input_map(M, d_t, d - d_t)
        idx = jnp.arange(3)
        mask = jnp.concatenate([idx < d_t, idx < d - d_t])
    mask = jnp.ones(6, bool) if mask is None else jnp.asarray(mask).reshape(6).astype(bool)
    if saturation not in ("clip", "scale"):
        raise ValueError(f"saturation must be 'clip' or 'scale', got {saturation!r}")
    if not 0.0 <= derivative_alpha < 1.0:
        raise ValueError(f"derivative_alpha must be in [0, 1), got {derivative_alpha}")
    # Inactive rows/columns are forced to identity so that M⁻¹ never mixes them in.
    act = mask[:, None] & mask[None, :]
    M = jnp.where(act, M, jnp.eye(6, dtype=dtype))
    M_inv = jnp.linalg.inv(M)
    return PDController(
        M_inv=M_inv,
        mask=mask,
        kp=_vec6(kp, "kp", dtype),
        kd=_vec6(kd, "kd", dtype),
        dt=jnp.asarray(dt, dtype),
        alpha=jnp.asarray(derivative_alpha, dtype),
        u_max=_vec6(u_max, "u_max", dtype),
        tol_t=jnp.asarray(tol_t, dtype),
        tol_r=jnp.asarray(tol_r, dtype),
        hold_steps=jnp.asarray(hold_steps, jnp.int32),
        run_forever=jnp.asarray(run_forever, bool),
        saturation=saturation,
    )


def pd_init(params: PDController) -> PDState:
    """Fresh controller state (no previous measurement)."""
    dtype = params.M_inv.dtype
    return PDState(
        prev_q=jnp.zeros(6, dtype),
        deriv=jnp.zeros(6, dtype),
        count=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), bool),
        started=jnp.zeros((), bool),
        steps=jnp.zeros((), jnp.int32),
    )


def pd_restart(state: PDState) -> PDState:
    """``state`` with the derivative history and the convergence count forgotten: for a loop
    that held the body for steps the controller did not see (the next ė starts afresh)."""
    return PDState(
        prev_q=state.prev_q,
        deriv=state.deriv,
        count=jnp.zeros((), jnp.int32),
        done=state.done,
        started=jnp.zeros((), bool),
        steps=state.steps,
    )


def pd_step(
    params: PDController, state: PDState, q: jnp.ndarray, q_goal: jnp.ndarray
) -> tuple[jnp.ndarray, PDState, PDInfo]:
    """One control step (pure; jit/vmap friendly).

    Args:
        params: PDController.
        state: PDState from ``pd_init`` or the previous step.
        q: (6,) measured configuration [q_t (m); q_r (rad)] (ConfigSpace.to_config).
        q_goal: (6,) goal configuration.

    Returns:
        u: (6,) command in the slots of the input map (0 on inactive slots and once done),
            to be held for dt.
        state: next PDState.
        info: PDInfo.
    """
    assert q.shape == (6,) and q_goal.shape == (6,), (q.shape, q_goal.shape)
    m = params.mask
    e = jnp.where(m, q_goal - q, 0.0)
    de = jnp.where(m & state.started, -(q - state.prev_q), 0.0)
    deriv = jnp.where(state.started, params.alpha * state.deriv + (1.0 - params.alpha) * de, 0.0)
    dq = params.kp * e + params.kd * deriv
    u = matvec(params.M_inv, dq) / params.dt  # multiply-adds: exact float32, no GEMM kernel
    u = jnp.where(m, u, 0.0)
    over = jnp.abs(u) > params.u_max
    if params.saturation == "clip":
        u = jnp.clip(u, -params.u_max, params.u_max)
    else:
        ratio = jnp.where(over, params.u_max / jnp.where(over, jnp.abs(u), 1.0), 1.0)
        u = u * jnp.min(ratio)

    err_t = jnp.linalg.norm(e[:3])
    err_r = jnp.linalg.norm(e[3:])
    within = (err_t <= params.tol_t) & (err_r <= params.tol_r)
    count = jnp.where(within, state.count + 1, 0)
    done = state.done | (~params.run_forever & (count >= params.hold_steps))
    u = jnp.where(done, 0.0, u)
    new_state = PDState(
        prev_q=q,
        deriv=deriv,
        count=count.astype(jnp.int32),
        done=done,
        started=jnp.ones((), bool),
        steps=state.steps + 1,
    )
    info = PDInfo(
        error=e,
        error_t=err_t,
        error_r=err_r,
        within_tolerance=within,
        done=done,
        saturated=jnp.any(over & m),
        dq_desired=dq,
    )
    return u, new_state, info
