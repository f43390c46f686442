"""Random exploration policy for the identification stage (paper Section II-A).

Joint-velocity commands that are smooth (a sum of a few random sinusoids per joint), seeded,
and keep the body in view: the policy dead-reckons q from its own commands (q_dot = u, exact
for the T-shape's velocity actuation) and (i) pulls back with a proportional term once q passes
a soft limit, (ii) clips the command so that q never passes a hard limit inside the joint range.
The joint ranges are checked at world construction to keep every body point in the image, so
(ii) guarantees visibility.

The same algorithm twice, on the same parameters: ``explore`` (NumPy float64, a seeded
Generator) for the pixel-level world, and ``explore_jax`` (a JAX key, ``lax.scan``, jit- and
vmap-friendly) for the MJX batch. ``commands_np`` / ``commands_jax`` take explicit parameters,
so the two paths can be checked against each other. Either's output u: (T, 3) float, rows
(v1 m/s, v2 m/s, w rad/s), drives both ``TShapeWorld.apply`` and ``MJXWorld.step``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from kpservo._struct import pytree_dataclass


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    """Exploration policy parameters (plain values; static under jit)."""

    steps: int = 120  # T, number of commands (the paper's identification sequence length)
    dt_s: float = 0.1  # control interval, seconds (must match the world's dt_s)
    max_speed: tuple[float, float, float] = (0.05, 0.05, 0.8)  # |u_j| bound: m/s, m/s, rad/s
    num_sines: int = 4  # sinusoids per joint
    freq_hz: tuple[float, float] = (0.04, 0.35)  # frequency range of the sinusoids, Hz
    soft_fraction: float = 0.7  # soft limit at this fraction of each joint's half range
    hard_fraction: float = 0.92  # never dead-reckon past this fraction
    pull_gain: float = 1.5  # 1/s: extra speed toward the centre per unit of soft-limit excess

    def __post_init__(self) -> None:
        if self.steps < 1 or self.num_sines < 1:
            raise ValueError(
                f"steps and num_sines must be >= 1, got {self.steps}, {self.num_sines}"
            )
        if not 0 < self.soft_fraction < self.hard_fraction <= 1:
            raise ValueError(
                "need 0 < soft_fraction < hard_fraction <= 1, got "
                f"{self.soft_fraction}, {self.hard_fraction}"
            )
        if not 0 < self.freq_hz[0] <= self.freq_hz[1]:
            raise ValueError(f"freq_hz must be 0 < lo <= hi, got {self.freq_hz}")
        if min(self.max_speed) <= 0 or self.dt_s <= 0:
            raise ValueError("max_speed and dt_s must be positive")


@pytree_dataclass
class ExploreParams:
    """Random draws of one exploration run.

    Attributes:
        freq: (3, K) Hz.
        phase: (3, K) radians.
        amp: (3, K) weights, each row sums to 1 (so |base u_j| <= max_speed_j).
    """

    freq: jnp.ndarray
    phase: jnp.ndarray
    amp: jnp.ndarray


def _check_range(joint_range) -> None:
    jr = np.asarray(joint_range)
    if jr.shape != (3, 2) or not np.all(jr[:, 1] > jr[:, 0]):
        raise ValueError(f"joint_range must be (3, 2) with lo < hi, got {jr!r}")


def sample_params_np(rng: np.random.Generator, cfg: ExploreConfig) -> ExploreParams:
    k = cfg.num_sines
    lo, hi = cfg.freq_hz
    freq = np.exp(rng.uniform(np.log(lo), np.log(hi), (3, k)))
    phase = rng.uniform(0, 2 * np.pi, (3, k))
    a = rng.uniform(0.3, 1.0, (3, k)) * rng.choice([-1.0, 1.0], (3, k))
    amp = a / np.abs(a).sum(axis=1, keepdims=True)
    return ExploreParams(freq, phase, amp)


def sample_params_jax(key: jax.Array, cfg: ExploreConfig) -> ExploreParams:
    k = cfg.num_sines
    kf, kp, ka, ks = jax.random.split(key, 4)
    lo, hi = cfg.freq_hz
    freq = jnp.exp(jax.random.uniform(kf, (3, k), minval=np.log(lo), maxval=np.log(hi)))
    phase = jax.random.uniform(kp, (3, k), maxval=2 * np.pi)
    a = jax.random.uniform(ka, (3, k), minval=0.3, maxval=1.0)
    a = a * jnp.where(jax.random.bernoulli(ks, 0.5, (3, k)), 1.0, -1.0)
    return ExploreParams(freq, phase, a / jnp.sum(jnp.abs(a), axis=1, keepdims=True))


def commands_np(
    params: ExploreParams, joint_range: np.ndarray, q0: np.ndarray, cfg: ExploreConfig
) -> np.ndarray:
    """-> u (T, 3) float64. joint_range: (3, 2) (m, m, rad); q0: (3,) start positions."""
    _check_range(joint_range)
    jr = np.asarray(joint_range, float)
    centre, half = jr.mean(axis=1), 0.5 * (jr[:, 1] - jr[:, 0])
    soft_lo, soft_hi = centre - cfg.soft_fraction * half, centre + cfg.soft_fraction * half
    hard_lo, hard_hi = centre - cfg.hard_fraction * half, centre + cfg.hard_fraction * half
    vmax = np.asarray(cfg.max_speed, float)
    freq, phase, amp = (np.asarray(x, float) for x in (params.freq, params.phase, params.amp))
    q = np.asarray(q0, float).copy()
    out = np.empty((cfg.steps, 3))
    for k in range(cfg.steps):
        t = k * cfg.dt_s
        base = vmax * np.sum(amp * np.sin(2 * np.pi * freq * t + phase), axis=1)
        excess = np.maximum(q - soft_hi, 0) + np.minimum(q - soft_lo, 0)
        u = np.clip(base - cfg.pull_gain * excess, -vmax, vmax)
        u = np.clip(u, (hard_lo - q) / cfg.dt_s, (hard_hi - q) / cfg.dt_s)
        out[k] = u
        q = q + u * cfg.dt_s
    return out


def commands_jax(
    params: ExploreParams, joint_range: jnp.ndarray, q0: jnp.ndarray, cfg: ExploreConfig
) -> jnp.ndarray:
    """The same as ``commands_np`` in JAX (single instance; vmap over worlds). -> u (T, 3)."""
    assert joint_range.shape == (3, 2), joint_range.shape
    assert q0.shape == (3,), q0.shape
    centre = jnp.mean(joint_range, axis=1)
    half = 0.5 * (joint_range[:, 1] - joint_range[:, 0])
    soft_lo, soft_hi = centre - cfg.soft_fraction * half, centre + cfg.soft_fraction * half
    hard_lo, hard_hi = centre - cfg.hard_fraction * half, centre + cfg.hard_fraction * half
    vmax = jnp.asarray(cfg.max_speed, q0.dtype)

    def body(q, k):
        t = k * cfg.dt_s
        base = vmax * jnp.sum(params.amp * jnp.sin(2 * jnp.pi * params.freq * t + params.phase), 1)
        excess = jnp.maximum(q - soft_hi, 0) + jnp.minimum(q - soft_lo, 0)
        u = jnp.clip(base - cfg.pull_gain * excess, -vmax, vmax)
        u = jnp.clip(u, (hard_lo - q) / cfg.dt_s, (hard_hi - q) / cfg.dt_s)
        return q + u * cfg.dt_s, u

    _, u = jax.lax.scan(body, q0, jnp.arange(cfg.steps, dtype=q0.dtype))
    return u


def explore(
    seed: int,
    joint_range: np.ndarray,
    q0: np.ndarray | None = None,
    cfg: ExploreConfig | None = None,
) -> np.ndarray:
    """Seeded exploration commands for a world with ``joint_range`` (3, 2), starting at q0
    (default 0). -> u (T, 3) float64 (m/s, m/s, rad/s)."""
    cfg = cfg if cfg is not None else ExploreConfig()
    rng = np.random.default_rng([int(seed), 0xE8])
    q0 = np.zeros(3) if q0 is None else np.asarray(q0, float)
    return commands_np(sample_params_np(rng, cfg), joint_range, q0, cfg)


def explore_jax(
    key: jax.Array,
    joint_range: jnp.ndarray,
    q0: jnp.ndarray | None = None,
    cfg: ExploreConfig | None = None,
) -> jnp.ndarray:
    """JAX exploration commands (single world; vmap over keys/q0). -> u (T, 3) float32."""
    cfg = cfg if cfg is not None else ExploreConfig()
    joint_range = jnp.asarray(joint_range, jnp.float32)
    q0 = jnp.zeros(3, jnp.float32) if q0 is None else jnp.asarray(q0, jnp.float32)
    return commands_jax(sample_params_jax(key, cfg), joint_range, q0, cfg)


def integrate(q0: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Dead-reckoned joint trajectory: q (T+1, 3) with q[k+1] = q[k] + u[k] dt."""
    u = np.asarray(u, float)
    return np.concatenate([np.asarray(q0, float)[None], q0 + np.cumsum(u * dt, axis=0)])
