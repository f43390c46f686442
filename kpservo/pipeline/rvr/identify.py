"""RVR identification (``identify_rvr``) and the 1-DoF model it yields (``AxisModel``).

``identify_from_frames`` plus two RVR-specific fixes. (1) The axis-angle coordinate of a turn of
more than 180° wraps (so3.log gives θ ≤ π): the PCA does not mind (every r_k stays parallel to
the axis, the sign flips at π: still rank 1), but the increments q_{k+1} − q_k jump by 2π, so M
is refitted on the unwrapped coordinate. (2) A straight drive barely rotates, so the pivot of
the pivot-compensated translation is unobservable there (a 1 mm pose error over 0.05 rad moves
it by 2 cm); below ``pivot_min_rotation_deg`` of rotation the pivot is pinned to the keypoint
centroid, i.e. the translation is the displacement of the body's centre.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from kpservo.identify import discover_config_space, fit_input_map_report
from kpservo.pipeline.identification import (
    Identification,
    IdentificationConfig,
    identify_from_frames,
)
from kpservo.pipeline.rvr.excitation import INPUT_OF_DOF, KINDS, SLOT_OF_DOF, infer_kind
from kpservo.rgbd import RGBDFrame


@dataclasses.dataclass(frozen=True)
class RVRIdentifyConfig:
    """Identification of one RVR sequence.

    Attributes:
        ident: the generic stage's settings (tracker, seeds, depth, RANSAC-KU, rank threshold).
        pivot_min_rotation_deg: below this RMS rotation the pivot is pinned to the keypoint
            centroid (see module docstring).
    """

    ident: IdentificationConfig = dataclasses.field(default_factory=IdentificationConfig)
    pivot_min_rotation_deg: float = 5.0


def identify_rvr(
    frames: Sequence[RGBDFrame],
    commands: np.ndarray,
    dt: float,
    cfg: RVRIdentifyConfig | None = None,
) -> Identification:
    """Identify the active DoF of one RVR sequence: frames I_0..I_T, commands (T, 2) [v, ω].

    Returns the generic ``Identification`` with its space re-discovered (pivot rule above),
    ``q`` (T+1, 6) with an unwrapped rotation coordinate, and ``M`` (d, 2) refitted on it.
    ``fit`` gains ``kind`` (the commanded kind) and ``axis`` (the 1-DoF model, see ``AxisModel``).
    """
    cfg = cfg or RVRIdentifyConfig()
    commands = np.asarray(commands, np.float64)
    if commands.ndim != 2 or commands.shape[1] != 2:
        raise ValueError(f"RVR commands must be (T, 2) [v m/s, ω rad/s], got {commands.shape}")
    kind = infer_kind(commands)
    ident = identify_from_frames(frames, commands, dt, cfg.ident)
    R = jnp.asarray(ident.rotations, jnp.float32)
    t = jnp.asarray(ident.translations, jnp.float32)
    ok = np.asarray(ident.pose_ok, bool)
    centroid = np.asarray(ident.P0, np.float64)[np.asarray(ident.valid0, bool)].mean(axis=0)
    rot_rms = float(np.asarray(ident.space.rms_r)[0])
    pin = rot_rms < math.radians(cfg.pivot_min_rotation_deg)
    space = discover_config_space(
        R, t, ratio_threshold=cfg.ident.ratio_threshold,
        translation_origin=cfg.ident.translation_origin,
        ref_centroid=jnp.asarray(centroid, jnp.float32), valid=jnp.asarray(ok),
        # λ ≫ tr(G): the regulariser wins, pivot = centroid (pinned).
        pivot_reg_abs=1e6 if pin else 1e-6,
    )  # fmt: skip
    q = np.asarray(space.to_configs(R, t), np.float64)
    d_t, d_r = space.d_t, space.d_r
    qd = _unwrap_rotation(np.asarray(space.trim(jnp.asarray(q))), d_t, d_r)
    q[:, :d_t] = qd[:, :d_t]
    q[:, 3 : 3 + d_r] = qd[:, d_t:]
    step_ok = ok[:-1] & ok[1:]
    fit = fit_input_map_report(
        jnp.asarray(qd, jnp.float32), jnp.asarray(commands, jnp.float32), dt,
        valid=jnp.asarray(step_ok), robust=cfg.ident.robust_fit,
    )  # fmt: skip
    M = np.asarray(fit.M, np.float64)
    info = {
        "cond": float(fit.cond),
        "residual_rms": float(fit.residual_rms),
        "rank": int(fit.rank),
        "ok": bool(fit.ok),
        "num_samples": int(fit.num_samples),
        "kind": kind,
        "pivot_pinned": bool(pin),
    }
    ident = dataclasses.replace(ident, space=space, q=q, M=M, fit=info)
    try:
        info["axis"] = AxisModel.from_identification(ident, kind).to_dict()
    except ValueError as e:  # the commanded DoF was not found: keep the reason in the record
        info["axis_error"] = str(e)
    return ident


def _unwrap_rotation(qd: np.ndarray, d_t: int, d_r: int) -> np.ndarray:
    """(T+1, d) trimmed q -> the same with a single rotation coordinate unwrapped in time."""
    qd = np.array(qd, np.float64)
    if d_r == 1:
        qd[:, d_t] = np.unwrap(qd[:, d_t])
    return qd


@dataclasses.dataclass(frozen=True)
class AxisModel:
    """One discovered DoF and its input: ṡ = gain · u[input_index].

    Attributes:
        dof: "translation" (s = q_t[0], metres) or "rotation" (s = q_r[0], radians).
        row: row of the (d × 2) M for s. input_index: 0 (v) or 1 (ω).
        gain: M[row, input_index] (m per m, or rad per rad).
        axis: (3,) the discovered direction in the camera frame (axes_t[:, 0] or axes_r[:, 0]).
        sigma_ratio: σ1/σ2 of that PCA.
    """

    dof: str
    row: int
    input_index: int
    gain: float
    axis: tuple[float, float, float]
    sigma_ratio: float

    @staticmethod
    def from_identification(ident: Identification, dof: str | None = None) -> AxisModel:
        dof = dof or ident.fit.get("kind") or infer_kind(ident.commands)
        if dof not in KINDS:
            raise ValueError(f"dof must be one of {KINDS}, got {dof!r}")
        d_t, d_r = ident.dims
        if dof == "translation" and d_t < 1:
            raise ValueError("no translational DoF was discovered in this identification")
        if dof == "rotation" and d_r < 1:
            raise ValueError("no rotational DoF was discovered in this identification")
        row = 0 if dof == "translation" else d_t
        col = INPUT_OF_DOF[dof]
        M = np.asarray(ident.M, np.float64)
        if M.shape != (d_t + d_r, 2):
            raise ValueError(f"M must be ({d_t + d_r}, 2) for the RVR, got {M.shape}")
        gain = float(M[row, col])
        if not (np.isfinite(gain) and abs(gain) > 1e-6):
            raise ValueError(
                f"the fitted M has no usable {dof} gain ({gain}): was that input excited?"
            )
        space = ident.space
        axes = np.asarray(space.axes_t if dof == "translation" else space.axes_r)
        sv = np.asarray(
            space.singular_values_t if dof == "translation" else space.singular_values_r
        )
        return AxisModel(dof, row, col, gain, tuple(float(x) for x in axes[:, 0]),
                         float(sv[0] / max(sv[1], 1e-30)))  # fmt: skip

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def slot(self) -> int:
        return SLOT_OF_DOF[self.dof]
