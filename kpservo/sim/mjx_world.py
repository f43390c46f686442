"""The T-shape world on device: MJX, ``reset(key) -> State`` / ``step(state, u) -> State``.

The same MJCF as ``TShapeWorld`` (``tshape.build_model``). Worlds in a batch differ in the
plane's orientation relative to the camera, which, with gravity off, is a property of the
camera alone: each world's key draws T_cam_W (tilt, azimuth, yaw as in ``TShapeConfig``), its
initial joint positions, and carries its own key on. Impure setup (MJCF, ``put_model``, the
view check over every orientation the key may draw) happens once, in the constructor.

Single-instance ``reset``/``step``; ``reset_jit``/``step_jit`` are them jitted, and
``reset_batch``/``step_batch`` their jitted vmaps (keys (B,), u (B, 3)).

Physics (``physics=``): ``"mjx"`` runs ``mjx.step`` for every substep. ``"chain"`` runs the
same integrator in closed form for what this model is: a contact-free, gravity-free chain of
slide/hinge joints with a constant diagonal mass matrix, velocity actuators and soft joint
limits, where MuJoCo's step reduces to per-joint scalar arithmetic (the constraint solve
included: with a diagonal M each limit row is its own 1-D problem, whose Newton solution is
closed form). ``mjx.step`` costs tens of kernels and a constraint-solver while loop (a
device-to-host sync per iteration) per substep; this is one elementwise fusion for all
substeps. ``"auto"`` (default) takes "chain" when the constructor's model checks pass (see
``_chain_constants``), else "mjx". tests/sim/test_mjx_world.py checks "chain" against
``mjx.step`` in and beyond the limits. After either, ``mjx.kinematics`` refreshes xpos/xmat;
"chain" updates qpos, qvel, ctrl and time of ``mjx.Data`` and leaves the solver's scratch
fields (qacc, efc_*, forces) as they were.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from kpservo._struct import pytree_dataclass
from kpservo.geometry import so3
from kpservo.geometry.pinhole import project_points
from kpservo.geometry.se3 import Pose, inverse_np
from kpservo.geometry.smallmat import matmul as matmul3
from kpservo.geometry.smallmat import matvec as matvec3
from kpservo.sim import tshape
from kpservo.sim.camera import camera_pose_in_plane

METRIC_KEYS = ("in_view", "min_margin_px")
PHYSICS = ("auto", "chain", "mjx")


@pytree_dataclass
class MJXState:
    """One world's state (a batch of them under vmap).

    Attributes:
        data: mjx.Data (qpos (3,) m, m, rad; xpos/xmat refreshed after every step).
        T_cam_W: this world's camera extrinsics (maps plane-frame points to the camera).
        key: PRNG key carried for later draws.
        step: () int32 control steps taken.
        metrics: {"in_view": () bool, all top-face corners inside the image;
                  "min_margin_px": () float32, smallest distance of a corner to the border}.
    """

    data: mjx.Data
    T_cam_W: Pose
    key: jax.Array
    step: jnp.ndarray
    metrics: dict


# --------------------------------------------------------------------------------------------
# Pure JAX kinematics (single instance)
# --------------------------------------------------------------------------------------------


def body_pose_plane_jax(q: jnp.ndarray, hinge_xy: jnp.ndarray) -> Pose:
    """T_W_B at q = (q1 m, q2 m, q3 rad): Rz(q3)(p - a) + a + (q1, q2, 0). q: (3,)."""
    assert q.shape == (3,), q.shape
    a = jnp.concatenate([hinge_xy, jnp.zeros(1, q.dtype)])
    R = so3.rot_z(q[2])
    return Pose(R, a - matvec3(R, a) + jnp.concatenate([q[:2], jnp.zeros(1, q.dtype)]))


# --------------------------------------------------------------------------------------------
# World
# --------------------------------------------------------------------------------------------


class MJXWorld:
    """A batchable MJX T-shape world.

    Args:
        config: the world's parameters; plane angles left None in it are drawn per world by
            ``reset``'s key (tilt uniform in [0, max_tilt_deg]), fixed ones are shared.
        init_fraction: reset draws q uniformly within this fraction of the joint ranges
            (0: every world starts at q = 0). Exploration from there: pass q0 to
            ``explore_jax`` so its dead-reckoning starts where the world does.

    Raises ValueError if some orientation the key may draw takes the body out of view.
    """

    def __init__(
        self,
        config: tshape.TShapeConfig | None = None,
        init_fraction: float = 0.5,
        physics: str = "auto",
    ):
        self.config = config = config if config is not None else tshape.TShapeConfig()
        if physics not in PHYSICS:
            raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
        if not 0 <= init_fraction <= 1:
            raise ValueError(f"init_fraction must lie in [0, 1], got {init_fraction}")
        self.init_fraction = float(init_fraction)
        self._check_all_orientations()
        tilt, az, yaw = config.plane_angles_rad()
        self.mj_model = tshape.build_model(
            config, camera_pose_in_plane(tilt, az, yaw, config.camera_distance_m)
        )
        # This process's own device: MJX's default, jax.devices()[0], belongs to process 0 in a
        # jax.distributed job, and a model there cannot be read elsewhere.
        self.model = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
        self.body_id = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "tshape")
        chain, why = _chain_constants(self.mj_model)
        if physics == "chain" and chain is None:
            raise ValueError(f"physics='chain' does not fit this model: {why}")
        self._chain = chain if physics != "mjx" else None
        self.physics = "chain" if self._chain is not None else "mjx"
        self.joint_range = np.asarray(self.mj_model.jnt_range, np.float32).copy()
        self._hinge_xy = np.asarray(config.hinge_xy_m, np.float32)
        self._corners = tshape.top_face_corners(config).astype(np.float32)
        intr = config.intrinsics()
        self._intr = np.array([intr.fx, intr.fy, intr.cx, intr.cy], np.float32)
        self._size = (intr.width, intr.height)
        # Jitted forms (reset/step themselves are plain, so they trace inside any jit/vmap;
        # called eagerly they would dispatch MJX op by op, which takes minutes).
        self.reset_jit = jax.jit(self.reset)
        self.step_jit = jax.jit(self.step)
        self.reset_batch = jax.jit(jax.vmap(self.reset))
        self.step_batch = jax.jit(jax.vmap(self.step))

    def _check_all_orientations(self) -> None:
        """Every orientation ``reset`` may draw keeps the body in view (conservative).

        The reachable body lies within the disc of radius slide_range * sqrt(2) + max |p - a|
        around the plane centre (at both faces), which is symmetric under azimuth. Yaw is a
        rotation of the image about the principal point (R_W_cam = R_tilt R0 Rz(-yaw)), so when
        yaw is drawn, the disc's image must fit the image's inscribed circle; otherwise its
        image must fit the rectangle, for every azimuth that may be drawn. Tilt is sampled
        every 0.5 deg, azimuth every 2 deg (the view margin covers the gaps).
        """
        cfg = self.config
        intr = cfg.intrinsics()
        xy = tshape.t_outline(cfg) - np.asarray(cfg.hinge_xy_m)
        radius = cfg.slide_range_m * math.sqrt(2) + float(np.max(np.linalg.norm(xy, axis=1)))
        ang = np.linspace(0, 2 * np.pi, 180, endpoint=False)  # 2 deg: chord sag < 0.1 mm
        ring = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros_like(ang)], 1)
        a = np.array([*cfg.hinge_xy_m, 0.0])
        disc = np.concatenate([ring + a, ring + a + [0, 0, cfg.thickness_m]])
        n_t = int(math.ceil(cfg.max_tilt_deg / 0.5)) + 1
        tilts = (
            [cfg.tilt_deg] if cfg.tilt_deg is not None else np.linspace(0, cfg.max_tilt_deg, n_t)
        )
        m = cfg.view_margin_px
        if cfg.yaw_deg is None:
            limit = min(intr.cx, intr.cy) - m
            for t in tilts:
                T = camera_pose_in_plane(math.radians(t), 0.0, 0.0, cfg.camera_distance_m)
                R, c = np.asarray(T.R), np.asarray(T.t)
                pc = (disc - c) @ R
                rho = np.hypot(*(tshape.project_np(pc, intr) - [intr.cx, intr.cy]).T)
                if np.any(pc[:, 2] <= cfg.near_m) or rho.max() > limit:
                    raise ValueError(
                        f"plane orientation with tilt {t:.2f} deg, which reset() may draw with any "
                        f"yaw, takes the body out of view: its reach (radius {radius:.3f} m) "
                        f"images up to {rho.max():.1f} px from the image centre, beyond the "
                        f"{limit:.1f} px that every yaw allows; reduce the ranges or the tilt"
                    )
        else:
            azs = [cfg.azimuth_deg] if cfg.azimuth_deg is not None else np.arange(0, 360, 2.0)
            lo = np.array([m, m])
            hi = np.array([intr.width - 1 - m, intr.height - 1 - m])
            for t in tilts:
                poses = [
                    camera_pose_in_plane(
                        math.radians(t),
                        math.radians(az),
                        math.radians(cfg.yaw_deg),
                        cfg.camera_distance_m,
                    )
                    for az in azs
                ]
                R = np.stack([np.asarray(p.R) for p in poses])  # (A, 3, 3) R_W_cam
                c = np.stack([np.asarray(p.t) for p in poses])  # (A, 3)
                pc = (disc[None] - c[:, None]) @ R  # (A, N, 3): R^T (p - c) per row
                uv = project_points(pc, intr.fx, intr.fy, intr.cx, intr.cy)
                bad = np.any((uv < lo) | (uv > hi), axis=(1, 2)) | np.any(
                    pc[..., 2] <= cfg.near_m, 1
                )
                if np.any(bad):
                    az = azs[int(np.argmax(bad))]
                    raise ValueError(
                        f"plane orientation (tilt {t:.2f} deg, azimuth {az:.0f} deg), which "
                        f"reset() may draw, takes the body out of view: its reach (radius "
                        f"{radius:.3f} m) leaves the image with a {m} px margin; reduce the "
                        "ranges or the tilt"
                    )
        # The background must fill the view at the largest tilt (worst case over az and yaw).
        t_max = max(tilts)
        for az in (0.0, 45.0, 90.0):
            for yaw in (0.0, 45.0, 90.0, 135.0):
                T = camera_pose_in_plane(
                    math.radians(t_max), math.radians(az), math.radians(yaw), cfg.camera_distance_m
                )
                why = tshape.view_violation(cfg, inverse_np(T), disc[:1])
                if why is not None and ("background" in why or "horizon" in why):
                    raise ValueError(f"plane orientation (tilt {t_max:.1f} deg): {why}")

    # ---- single instance -------------------------------------------------------------------

    def sample_T_cam_W(self, key: jax.Array) -> Pose:
        """Draw this world's camera extrinsics (T_cam_W) from ``key``."""
        cfg = self.config
        k1, k2, k3 = jax.random.split(key, 3)
        tilt = (
            jnp.deg2rad(cfg.tilt_deg)
            if cfg.tilt_deg is not None
            else jax.random.uniform(k1, maxval=math.radians(cfg.max_tilt_deg))
        )
        az = (
            jnp.deg2rad(cfg.azimuth_deg)
            if cfg.azimuth_deg is not None
            else jax.random.uniform(k2, maxval=2 * math.pi)
        )
        yaw = (
            jnp.deg2rad(cfg.yaw_deg)
            if cfg.yaw_deg is not None
            else jax.random.uniform(k3, maxval=2 * math.pi)
        )
        return camera_pose_in_plane(tilt, az, yaw, cfg.camera_distance_m).inverse()

    def reset(
        self, key: jax.Array, qpos: jnp.ndarray | None = None, T_cam_W: Pose | None = None
    ) -> MJXState:
        """A fresh world from ``key``: camera extrinsics and q drawn (unless given)."""
        k_cam, k_q, k_next = jax.random.split(key, 3)
        if T_cam_W is None:
            T_cam_W = self.sample_T_cam_W(k_cam)
        else:
            T_cam_W = Pose(jnp.asarray(T_cam_W.R, jnp.float32), jnp.asarray(T_cam_W.t, jnp.float32))
        if qpos is None:
            lo = jnp.asarray(self.joint_range[:, 0]) * self.init_fraction
            hi = jnp.asarray(self.joint_range[:, 1]) * self.init_fraction
            qpos = jax.random.uniform(k_q, (3,), minval=lo, maxval=hi)
        qpos = jnp.asarray(qpos, jnp.float32)
        assert qpos.shape == (3,), qpos.shape
        data = mjx.make_data(self.model).replace(qpos=qpos)
        data = mjx.kinematics(self.model, data)  # xpos/xmat; step() runs the full forward
        state = MJXState(
            data=data,
            T_cam_W=T_cam_W,
            key=k_next,
            step=jnp.zeros((), jnp.int32),
            metrics={},
        )
        return _with_metrics(self, state)

    def step(self, state: MJXState, u: jnp.ndarray) -> MJXState:
        """Hold joint velocity u = (v1 m/s, v2 m/s, w rad/s), (3,), for one control interval
        (``config.substeps`` physics steps in ``lax.scan``)."""
        assert u.shape == (3,), u.shape
        u = u.astype(state.data.qpos.dtype)
        data = state.data.replace(ctrl=u)
        if self.config.velocity_mode == "kinematic":
            data = data.replace(qvel=u)

        if self._chain is not None:
            data = _chain_steps(self._chain, data, self.config.substeps)
            data = self._chain_kinematics(data)
        else:

            def substep(d, _):
                return mjx.step(self.model, d), None

            data, _ = jax.lax.scan(substep, data, None, length=self.config.substeps)
            data = mjx.kinematics(self.model, data)  # xpos/xmat of the new qpos
        state = MJXState(
            data=data, T_cam_W=state.T_cam_W, key=state.key, step=state.step + 1, metrics={}
        )
        return _with_metrics(self, state)

    def _chain_kinematics(self, data: mjx.Data) -> mjx.Data:
        # The T's body frame in closed form (body_pose_plane_jax; the test of pose_from_q
        # against mjx.kinematics holds it to MJX's): xpos, xmat, xquat of the body. The other
        # derived frames (geoms, inertial) stay as reset left them: nothing here reads them.
        T = body_pose_plane_jax(data.qpos, jnp.asarray(self._hinge_xy))
        half = 0.5 * data.qpos[2]
        zero = jnp.zeros_like(half)
        quat = jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)])
        b = self.body_id
        return data.replace(
            xpos=data.xpos.at[b].set(T.t),
            xmat=data.xmat.at[b].set(T.R.reshape(data.xmat.shape[1:])),
            xquat=data.xquat.at[b].set(quat),
        )

    def body_pose_cam(self, state: MJXState) -> Pose:
        """T_cam_B from the MJX body pose (xpos, xmat of the T): p_cam = R p_B + t."""
        return body_pose_cam(state, self.body_id)

    def pose_from_q(self, T_cam_W: Pose, q: jnp.ndarray) -> Pose:
        """T_cam_B at joint positions q (3,), by forward kinematics without MJX."""
        T_W_B = body_pose_plane_jax(q, jnp.asarray(self._hinge_xy))
        return Pose(matmul3(T_cam_W.R, T_W_B.R), matvec3(T_cam_W.R, T_W_B.t) + T_cam_W.t)

    @property
    def intrinsics_array(self) -> np.ndarray:
        """(4,) float32 [fx, fy, cx, cy] of every world's camera."""
        return self._intr.copy()


# --------------------------------------------------------------------------------------------
# Closed-form substeps of a contact-free slide/hinge chain (physics="chain")
# --------------------------------------------------------------------------------------------


def _chain_constants(m: mujoco.MjModel) -> tuple[dict | None, str]:
    """The per-joint constants of the closed-form step, or (None, why not).

    Holds when: implicitfast; no contacts, equalities, gravity or other bias forces; only
    slide/hinge joints (qpos = dof); no springs, damping, friction loss or armature-free
    coupling (the mass matrix is diagonal and the same at every q); one unclamped velocity
    actuator per joint (force kv (ctrl − q̇), gear 1, no activation).
    """
    if m.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return None, "integrator is not implicitfast"
    if m.neq or m.ntendon or m.nu != m.nv or m.njnt != m.nv or m.na:
        return None, "equalities, tendons, activations or not one actuator per joint"
    if not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT and m.ngeom > 0:
        contype = np.asarray(m.geom_contype) | np.asarray(m.geom_conaffinity)
        if np.any(contype):
            return None, "contacts are enabled"
    if m.opt.enableflags or m.opt.disableflags & ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT):
        return None, "option flags other than contact=disable"
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    if not np.all(np.isin(m.jnt_type, (slide, hinge))):
        return None, "joints other than slide/hinge"
    if np.any(m.dof_damping) or np.any(m.dof_frictionloss) or np.any(m.jnt_stiffness):
        return None, "joint damping, friction loss or stiffness"
    if np.any(getattr(m, "jnt_actfrclimited", 0)):
        return None, "actuator force limits on joints"
    vel = (
        np.all(m.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
        and np.all(m.actuator_dyntype == mujoco.mjtDyn.mjDYN_NONE)
        and np.all(m.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED)
        and np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
        and np.all(m.actuator_trnid[:, 0] == np.arange(m.nu))
        and np.allclose(m.actuator_gear[:, 0], 1.0)
        and not np.any(m.actuator_gear[:, 1:])
        and np.allclose(m.actuator_biasprm[:, 2], -m.actuator_gainprm[:, 0])
        and not np.any(m.actuator_biasprm[:, :2])
        and not np.any(m.actuator_ctrllimited)
        and not np.any(m.actuator_forcelimited)
    )
    if not vel:
        return None, "actuators are not plain velocity servos on the joints, in order"
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    masses = []
    for k in range(3):
        d.qpos[:] = 0.0 if k == 0 else rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1])
        d.qvel[:] = 0.0 if k == 0 else rng.normal(size=m.nv)
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        if np.any(np.abs(M - np.diag(np.diag(M))) > 1e-9 * np.max(np.diag(M))):
            return None, "the mass matrix is not diagonal"
        if np.any(np.abs(d.qfrc_bias) > 1e-9) or np.any(np.abs(d.qfrc_passive) > 1e-9):
            return None, "bias or passive forces (gravity, Coriolis, springs)"
        masses.append(np.diag(M).copy())
    if not np.allclose(masses[0], masses[1:], rtol=1e-9, atol=0):
        return None, "the mass matrix changes with q"
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)
    limited = np.asarray(m.jnt_limited, bool)
    big = np.float32(3e38)
    lo = np.where(limited, m.jnt_range[:, 0], -big)
    hi = np.where(limited, m.jnt_range[:, 1], big)
    return {
        "h": f32(m.opt.timestep),
        "mass": f32(masses[0]),
        "kv": f32(m.actuator_gainprm[:, 0]),
        "lo": f32(lo),
        "hi": f32(hi),
        "limited": jnp.asarray(limited),
        "margin": f32(m.jnt_margin),
        "invweight": f32(m.dof_invweight0),
        "solref": f32(m.jnt_solref),
        "solimp": f32(m.jnt_solimp),
    }, ""


def _limit_kbi(c: dict, pos: jnp.ndarray):
    """Stiffness, damping and impedance of the limit rows (as mjx.constraint._kbi). (nv,)"""
    timeconst, dampratio = c["solref"][:, 0], c["solref"][:, 1]
    timeconst = jnp.maximum(timeconst, 2 * c["h"])  # REFSAFE (on by default)
    dmin, dmax, width, mid, power = (c["solimp"][:, i] for i in range(5))
    dmin = jnp.clip(dmin, mujoco.mjMINIMP, mujoco.mjMAXIMP)
    dmax = jnp.clip(dmax, mujoco.mjMINIMP, mujoco.mjMAXIMP)
    width = jnp.maximum(mujoco.mjMINVAL, width)
    mid = jnp.clip(mid, mujoco.mjMINIMP, mujoco.mjMAXIMP)
    power = jnp.maximum(1, power)
    k = 1 / (dmax * dmax * timeconst * timeconst * dampratio * dampratio)
    b = 2 / (dmax * timeconst)
    k = jnp.where(c["solref"][:, 0] <= 0, -c["solref"][:, 0] / (dmax * dmax), k)
    b = jnp.where(c["solref"][:, 1] <= 0, -c["solref"][:, 1] / dmax, b)
    x = jnp.abs(pos) / width
    imp_a = (1.0 / jnp.power(mid, power - 1)) * jnp.power(x, power)
    imp_b = 1 - (1.0 / jnp.power(1 - mid, power - 1)) * jnp.power(jnp.maximum(1 - x, 0.0), power)
    imp = dmin + jnp.where(x < mid, imp_a, imp_b) * (dmax - dmin)
    imp = jnp.clip(imp, dmin, dmax)
    imp = jnp.where(x > 1.0, dmax, imp)
    return k, b, imp


def chain_substep(c: dict, q: jnp.ndarray, v: jnp.ndarray, u: jnp.ndarray):
    """One implicitfast step of the chain: (q, v, ctrl u), (nv,) each -> (q', v').

    MuJoCo's step, joint by joint (M diagonal, so nothing couples the joints):
    actuator force f = kv (u − v); unconstrained acceleration a0 = f / m; a violated limit
    (pos = min(q − lo, hi − q) − margin < 0, sign s toward the inside) is a soft row with
    reference acceleration aref = −b s v − k·imp·pos and D = 1 / max(invweight0 (1 − imp)/imp,
    mjMINVAL); the primal problem min ½ m (a − a0)² + ½ D min(s a − aref, 0)² gives
    force = D (aref − s a0) m / (m + D) when s a0 < aref, else 0 (the Newton solver's exact
    answer); implicitfast then takes a = (f + s·force) / (m + h kv), v' = v + h a,
    q' = q + h v'. (MuJoCo documentation, "Computation": constraint model and solver;
    mjx/_src/constraint.py, solver.py, forward.py.)
    """
    h, m, kv = c["h"], c["mass"], c["kv"]
    f = kv * u - kv * v
    a0 = f / m
    dist_min = q - c["lo"]
    dist_max = c["hi"] - q
    pos = jnp.minimum(dist_min, dist_max) - c["margin"]
    active = c["limited"] & (pos < 0)
    s = jnp.where(dist_min < dist_max, 1.0, -1.0)
    k, b, imp = _limit_kbi(c, pos)
    r = jnp.maximum(c["invweight"] * (1 - imp) / imp, mujoco.mjMINVAL)
    D = 1.0 / r
    aref = -b * (s * v) - k * imp * pos
    jar0 = s * a0 - aref
    push = active & (jar0 < 0)
    force = jnp.where(push, -D * jar0 * m / (m + D), 0.0)
    a = (f + s * force) / (m + h * kv)
    v = v + h * a
    return q + h * v, v


def _chain_steps(c: dict, data: mjx.Data, substeps: int) -> mjx.Data:
    q, v, u, time = data.qpos, data.qvel, data.ctrl, data.time
    for _ in range(substeps):  # unrolled: a few scalar ops per joint, one fusion in all
        q, v = chain_substep(c, q, v, u)
        time = time + c["h"]
    return data.replace(qpos=q, qvel=v, time=time)


def body_pose_cam(state: MJXState, body_id: int) -> Pose:
    """T_cam_B of one world from ``data.xpos``/``data.xmat`` (single instance; vmap it)."""
    R_wb = state.data.xmat[body_id].reshape(3, 3)
    t_wb = state.data.xpos[body_id]
    R_cw = state.T_cam_W.R
    return Pose(matmul3(R_cw, R_wb), matvec3(R_cw, t_wb) + state.T_cam_W.t)


def _with_metrics(world: MJXWorld, state: MJXState) -> MJXState:
    T = body_pose_cam(state, world.body_id)
    pc = matvec3(T.R, jnp.asarray(world._corners)) + T.t  # (8, 3)
    fx, fy, cx, cy = (world._intr[i] for i in range(4))
    z = jnp.maximum(pc[:, 2], 1e-6)
    u, v = project_points(pc, fx, fy, cx, cy, z=z).T
    w, h = world._size
    margin = jnp.min(jnp.stack([u, v, (w - 1) - u, (h - 1) - v]))
    metrics = {
        "in_view": jnp.logical_and(margin >= 0, jnp.all(pc[:, 2] > 0)),
        "min_margin_px": margin.astype(jnp.float32),
    }
    return MJXState(state.data, state.T_cam_W, state.key, state.step, metrics)
