"""Pose from 2D–3D correspondences: Gauss–Newton on the reprojection error, depth as a weak prior.

A stereo camera's depth is the weakest part of a back-projected point: its error is correlated
over a few pixels and largely static, so two frames' back-projections disagree by more than
their pixels do. Here the reference 3D points ``p_i`` (e.g. I_0's depth averaged over still
frames) are moved by the pose and projected into the current image, and the cost is

    Σ_i w_i [ ρ(‖π(R p_i + t) − uv_i‖ / σ_px) + ((R p_i + t)_z − z_i)² / (σ_rel z_i)² ]

with ρ the Cauchy kernel on the pixel term (redescending: a gross outlier that RANSAC let
through loses its pull, where under Huber it keeps a bounded one) and the current depth z_i
(where valid) as a weak prior that only keeps the pose from sliding along the rays of a
near-planar point set. Levenberg–Marquardt with
Marquardt's diagonal scaling, a fixed number of steps (static), updated on the left about the
centroid of the moved points, normal equations from the analytic Jacobian (one pass over the
points per step; the 6×6 solve unrolled, no library call). Planar PnP has two
nearby minima near fronto-parallel views, so several starts (e.g. the previous frame's pose and
the RANSAC-KU pose) are refined and the one of lowest cost is kept.
(Reprojection-error pose refinement: Hartley & Zisserman, Multiple View Geometry, Sec. 7.2;
robust kernels by IRLS: Zhang, "Parameter estimation techniques", IVC 15(1), 1997.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from kpservo._struct import pytree_dataclass, static_field
from kpservo.geometry import depth_prior, so3
from kpservo.geometry.kabsch import usable
from kpservo.geometry.pinhole import back_project_points, project_points
from kpservo.geometry.refine import marquardt_solve
from kpservo.geometry.se3 import Pose
from kpservo.geometry.smallmat import matmul as smallmat_matmul
from kpservo.geometry.smallmat import matvec, rows_times, sym3_eigvalsh

_MIN_Z_M = 1e-3  # a moved point nearer than this (or behind the camera) counts as unused
PRIOR_FROM_RESIDUAL = 2.0  # depth prior σ = this × the KU fit's 3-D residual RMS (see below)


@pytree_dataclass
class ReprojectionNoise:
    """Noise model of the fit (plain values; vmap over worlds if they differ).

    Attributes:
        sigma_px: () pixel noise of the keypoints, pixels.
        depth_sigma_rel: () σ of the depth prior relative to z (e.g. 0.03 = 3 % of z): weak on
            purpose, larger than the sensor's per-frame noise, so the pixels decide.
        huber_px: () scale δ of the Cauchy kernel on the pixel residual, pixels (inf = plain
            least squares): residuals well under δ count fully, far beyond it hardly at all.
    """

    sigma_px: jnp.ndarray
    depth_sigma_rel: jnp.ndarray
    huber_px: jnp.ndarray

    @staticmethod
    def default(sigma_px=0.5, depth_sigma_rel=0.03, huber_px=2.0) -> ReprojectionNoise:
        return ReprojectionNoise(
            jnp.float32(sigma_px), jnp.float32(depth_sigma_rel), jnp.float32(huber_px)
        )


@pytree_dataclass
class ReprojectionResult:
    """Attributes:
    pose: the refined Pose (reference points -> current camera frame).
    rms_px: () RMS pixel residual over the used points at the returned pose.
    cost: () the final cost (whitened, robust).
    num_used: () int32, points used (valid, in front of the camera at the start).
    start: () int32, index of the start that won.
    ok: () bool, at least ``min_points`` used and everything finite.
    iterations: static number of LM steps per start.
    """

    pose: Pose
    rms_px: jnp.ndarray
    cost: jnp.ndarray
    num_used: jnp.ndarray
    start: jnp.ndarray
    ok: jnp.ndarray
    iterations: int = static_field(default=10)


LM_PASSES = ("fused", "materialized")


def refine_pose_reprojection(
    P_ref: jnp.ndarray,
    uv: jnp.ndarray,
    z: jnp.ndarray,
    valid: jnp.ndarray,
    intr: jnp.ndarray,
    starts: Pose,
    *,
    noise: ReprojectionNoise | None = None,
    iterations: int = 10,
    damping: float = 1e-3,
    min_points: int = 4,
    unroll: bool = False,
    lm_pass: str = "fused",
) -> ReprojectionResult:
    """Refine the pose that maps reference points into the current camera, from pixels.

    Args:
        P_ref: (N, 3) float, metres: reference 3D points (camera frame of the reference).
        uv: (N, 2) float, pixels: their keypoints in the current image.
        z: (N,) float, metres: current depth at ``uv`` (0 or NaN = no reading: no prior there).
        valid: (N,) bool: correspondences to use (e.g. RANSAC inliers); invalid rows may hold
            NaN.
        intr: (4,) float ``[fx, fy, cx, cy]`` pixels (``Intrinsics.as_array()``).
        starts: Pose with a leading axis (K, 3, 3) / (K, 3): the starting poses (K ≥ 1).
        noise: ``ReprojectionNoise`` (default ``ReprojectionNoise.default()``).
        iterations: static number of Levenberg–Marquardt steps per start.
        damping: initial Levenberg term on the scaled normal matrix (÷3.3 after a step that
            lowers the cost, ×10 after one that does not).
        min_points: fewest used correspondences for ``ok`` (4: the minimum of planar PnP).
        unroll: static; the steps written out one after another in the program (no loop:
            more to compile, fewer kernels on GPU) instead of a loop of known trip count.
        lm_pass: static; how a step's pass over the points is laid out: ``"fused"``, one
            reduction fusion computing every point's terms inside it (XLA recomputes them for
            each of the 27 sums), or ``"materialized"``, the 11 per-point factors written out
            first (an optimisation barrier) and the 27 sums taken from them.

    Returns:
        ReprojectionResult; finite on every input (the first start where nothing is usable).
    """
    P_ref, uv, z = jnp.asarray(P_ref), jnp.asarray(uv), jnp.asarray(z)
    n = P_ref.shape[0]
    if P_ref.shape != (n, 3) or uv.shape != (n, 2) or z.shape != (n,):
        raise ValueError(
            f"P_ref must be (N, 3), uv (N, 2), z (N,); got {P_ref.shape}, {uv.shape}, {z.shape}"
        )
    if lm_pass not in LM_PASSES:
        raise ValueError(f"lm_pass must be one of {LM_PASSES}, got {lm_pass!r}")
    valid = jnp.asarray(valid)
    if valid.shape != (n,):
        raise ValueError(f"valid must be ({n},), got {valid.shape}")
    if (
        starts.R.ndim != 3
        or starts.R.shape[1:] != (3, 3)
        or starts.t.shape != (starts.R.shape[0], 3)
    ):
        raise ValueError(f"starts must be a Pose of (K, 3, 3) / (K, 3), got {starts.R.shape}")
    noise = ReprojectionNoise.default() if noise is None else noise
    dtype = jnp.result_type(P_ref.dtype, uv.dtype, jnp.float32)
    intr = jnp.asarray(intr, dtype)
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]

    uv3 = jnp.concatenate([uv, jnp.ones((n, 1), uv.dtype)], axis=1)  # for the finiteness check
    use = usable(valid.astype(dtype), P_ref, uv3)
    P = jnp.where(use[:, None], P_ref.astype(dtype), jnp.array([0.0, 0.0, 1.0], dtype))
    uv = jnp.where(use[:, None], uv.astype(dtype), jnp.array([cx, cy], dtype))
    has_z = use & jnp.isfinite(z) & (z > 0)
    z = jnp.where(has_z, z.astype(dtype), 1.0)
    inv_sz = jnp.where(has_z, 1.0 / (noise.depth_sigma_rel * z), 0.0)
    inv_px = 1.0 / noise.sigma_px
    delta_h = noise.huber_px * inv_px
    inv_d2 = 1.0 / (delta_h * delta_h)
    use_f = use.astype(dtype)
    # The centroid of the moved used points is R p̄ + t (moving is affine): no pass over the
    # points per iteration for it. Zero when nothing is used, as the sum over no points was.
    n_use = jnp.sum(use_f)
    p_bar = jnp.sum(P * use_f[:, None], axis=0) / jnp.maximum(n_use, 1.0)
    t_share = jnp.where(n_use > 0, 1.0, 0.0)

    def centroid(R, t):
        return matvec(R, p_bar) + t * t_share

    def evaluate(R, t):
        """One pass over the points at (R, t): the cost and the normal
        equations (A (6, 6), g (6,)) of the left update about the centroid c, with the IRLS
        weights of this pose (the Cauchy kernel's √w on the pixel rows and the depth row).

        Residual rows of a point, whitened: r_u = (fx X/Z + cx − u)/σ_px, r_v likewise,
        r_z = (Z − z)/σ_z. With x' = exp(δω)(x − c) + c + δν, ∂x'/∂δω = −[x − c]×,
        ∂x'/∂δν = I, so a row with gradient g wrt X has Jacobian [(x − c) × g; g]: the
        analytic form of what forward-mode autodiff gave, in one fused reduction.
        """
        X = rows_times(P, R) + t
        front = X[:, 2] > _MIN_Z_M
        inv_z = 1.0 / jnp.where(front, X[:, 2], 1.0)
        w = use_f * front
        eu = (fx * X[:, 0] * inv_z + cx - uv[:, 0]) * inv_px
        ev = (fy * X[:, 1] * inv_z + cy - uv[:, 1]) * inv_px
        ez = (X[:, 2] - z) * inv_sz
        ru, rv, rz = eu * w, ev * w, ez * w
        r2 = ru * ru + rv * rv
        rho = 0.5 * delta_h**2 * jnp.log1p(r2 * inv_d2)
        cost = jnp.sum(rho + 0.5 * rz * rz)
        a = jnp.sqrt(1.0 / (1.0 + r2 * inv_d2)) * use_f * front  # √(Cauchy IRLS weight)
        ru, rv, rz = eu * a, ev * a, ez * a
        y = X - centroid(R, t)
        y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
        au, bu = a * inv_px * fx * inv_z, -a * inv_px * fx * X[:, 0] * inv_z * inv_z
        av, bv = a * inv_px * fy * inv_z, -a * inv_px * fy * X[:, 1] * inv_z * inv_z
        gz = a * inv_sz
        if lm_pass == "materialized":
            factors = jax.lax.optimization_barrier(
                jnp.stack([y0, y1, y2, au, bu, av, bv, gz, ru, rv, rz])
            )
            y0, y1, y2, au, bu, av, bv, gz, ru, rv, rz = factors
        # J rows [(y × g); g] for g = (au, 0, bu), (0, av, bv), (0, 0, gz); None = 0.
        rows = (
            ((y1 * bu, y2 * au - y0 * bu, -y1 * au, au, None, bu), ru),
            ((y1 * bv - y2 * av, -y0 * bv, y0 * av, None, av, bv), rv),
            ((y1 * gz, -y0 * gz, None, None, None, gz), rz),
        )

        def acc(terms):
            out = jnp.zeros_like(y0)
            for x in terms:
                out = out if x is None else out + x
            return out

        def prod(a_, b_):
            return None if a_ is None or b_ is None else a_ * b_

        ij = [(i, j) for i in range(6) for j in range(i, 6)]
        sums = [acc([prod(J[i], J[j]) for J, _ in rows]) for i, j in ij]
        sums += [acc([prod(J[i], r) for J, r in rows]) for i in range(6)]
        # One (27, N) stack summed over the points. Measured on an H100 (B = 1, loops kept):
        # 421 kernels a step this way, 457 with 27 separate sums (XLA split those).
        tot = jnp.sum(jnp.stack(sums), axis=1)
        at = {ij_: tot[k] for k, ij_ in enumerate(ij)}
        A = jnp.stack([jnp.stack([at[min(i, j), max(i, j)] for j in range(6)]) for i in range(6)])
        g = tot[len(ij) :]
        return cost, A, g

    def perturbed(R, t, d):
        dR = so3.exp(d[:3])
        c = centroid(R, t)
        return smallmat_matmul(dR, R), matvec(dR, t - c) + c + d[3:]

    def refine_one(R0, t0):
        def step(_, carry):
            R, t, lam, cost, A, g = carry
            d = marquardt_solve(A, g, lam)
            R_new, t_new = perturbed(R, t, d)
            cost_new, A_new, g_new = evaluate(R_new, t_new)
            better = jnp.isfinite(cost_new) & (cost_new < cost)
            pick = lambda new, old: jnp.where(better, new, old)
            lam = jnp.where(better, lam * 0.3, lam * 10.0)
            return (
                pick(R_new, R),
                pick(t_new, t),
                lam,
                pick(cost_new, cost),
                pick(A_new, A),
                pick(g_new, g),
            )

        # A fixed number of steps (a loop of known trip count; ``unroll`` writes it out). Each step
        # is one pass over the points at the candidate, giving its cost and, if it is kept,
        # the next step's normal equations; a rejected candidate leaves (A, g), as recomputing
        # them at the unchanged pose would.
        R, t = R0.astype(dtype), t0.astype(dtype)
        carry = (R, t, jnp.asarray(damping, dtype), *evaluate(R, t))
        R, t, _, cost, _, _ = jax.lax.fori_loop(
            0, int(iterations), step, carry, unroll=bool(unroll)
        )
        return R, t, cost

    Rs, ts, costs = jax.vmap(refine_one)(starts.R, starts.t)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    k = jnp.argmin(costs)
    R, t, cost = Rs[k], ts[k], costs[k]
    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t)) & jnp.isfinite(cost)
    R = jnp.where(finite, R, starts.R[0].astype(dtype))
    t = jnp.where(finite, t, starts.t[0].astype(dtype))
    X = rows_times(P, R) + t
    front = use & (X[:, 2] > _MIN_Z_M)
    r_px = (project_points(X, fx, fy, cx, cy, z=jnp.where(front, X[:, 2], 1.0)) - uv) * front[
        :, None
    ]
    num_used = jnp.sum(front).astype(jnp.int32)
    rms = jnp.sqrt(jnp.sum(r_px * r_px) / jnp.maximum(num_used, 1))
    ok = finite & (num_used >= min_points)
    return ReprojectionResult(
        Pose(R, t),
        jnp.where(ok, rms, jnp.inf).astype(dtype),
        jnp.where(finite, cost, jnp.inf).astype(dtype),
        num_used,
        k.astype(jnp.int32),
        ok,
        iterations=int(iterations),
    )


# ---------------------------------------------------------------------------------------------
# The estimator: RANSAC-KU for inliers and a start, then the reprojection fit
# ---------------------------------------------------------------------------------------------


@pytree_dataclass
class ReprojectionEstimate:
    """Result of ``estimate_pose_reprojection`` for one frame.

    Attributes:
        pose: Pose mapping reference points into the current camera (p_k = R p_0 + t); the
            identity when ``ok`` is False.
        inliers: (N,) bool, correspondences whose reprojection residual at ``pose`` is below
            ``inlier_px`` (all False when ``ok`` is False).
        num_inliers: () int32.
        rms_px: () RMS pixel residual over the inliers (0 when not ok).
        rms_m: () RMS 3-D residual ‖R p + t − q‖ over the inliers that have depth, metres.
        ku_pose: the RANSAC-KU pose (the 3-D fit), for comparison.
        ku_ok: () bool, RANSAC-KU's own verdict.
        start: () int32, the start that won the first fit (0 = RANSAC-KU, 1 = ``prev``).
        ok: () bool, at least ``min_inliers`` inliers that are not (nearly) collinear,
            everything finite, and (``require_depth``) RANSAC-KU ok.
    """

    pose: Pose
    inliers: jnp.ndarray
    num_inliers: jnp.ndarray
    rms_px: jnp.ndarray
    rms_m: jnp.ndarray
    ku_pose: Pose
    ku_ok: jnp.ndarray
    start: jnp.ndarray
    ok: jnp.ndarray


def estimate_pose_reprojection(
    key: jax.Array,
    P_ref: jnp.ndarray,
    uv: jnp.ndarray,
    z: jnp.ndarray,
    valid: jnp.ndarray,
    intr: jnp.ndarray,
    prev: Pose | None = None,
    prev_ok: jnp.ndarray | bool = False,
    *,
    num_hypotheses: int = 256,
    threshold: float | jnp.ndarray = 0.02,
    lo_iterations: int = 2,
    min_inliers: int = 8,
    noise: ReprojectionNoise | None = None,
    iterations: int = 8,
    inlier_px: float | jnp.ndarray = 3.0,
    require_depth: bool = True,
    scoring: str = "auto",
    unroll: bool = False,
    unroll_lm: bool | None = None,
    lm_pass: str = "fused",
    prior_adapt: float | jnp.ndarray | None = None,
    prior_adapt_center: str = "abs",
    prior_probe_rel: float | jnp.ndarray = 0.0,
    depth_model: str = "none",
) -> ReprojectionEstimate:
    """Pose of the current frame from reference 3D points and current keypoints.

    1. RANSAC-KU (``ransac_kabsch``) between ``P_ref`` and the current back-projections
       (``uv`` at depth ``z``, where there is a reading): inliers and a first pose;
    2. ``refine_pose_reprojection`` on those inliers (all valid points if RANSAC failed)
       started from the KU pose and from ``prev`` (the last frame's pose, where ``prev_ok``),
       keeping the better (planar PnP has two nearby minima near fronto-parallel); the depth
       prior's σ follows the KU fit's 3-D residual (``PRIOR_FROM_RESIDUAL`` times it, within
       [0.1 %, ``noise.depth_sigma_rel``] of z): clean depth keeps its weight, poor depth
       loses it;
    3. inliers anew, in the image: every valid correspondence (with or without a depth
       reading) whose reprojection residual is below ``inlier_px``; the fit once more on them.

    Args:
        key: PRNG key of RANSAC.
        P_ref: (N, 3) reference points, metres (e.g. I_0's depth averaged over still frames).
        uv: (N, 2) current keypoints, pixels. z: (N,) current depth at ``uv``, metres
            (0/NaN = none). valid: (N,) bool, tracked correspondences.
        intr: (4,) ``[fx, fy, cx, cy]``.
        prev, prev_ok: an extra start and whether to use it.
        num_hypotheses, threshold, lo_iterations: RANSAC-KU's (static H; threshold in metres).
        min_inliers: fewest final inliers for ``ok``.
        noise: the fit's noise model (``ReprojectionNoise.default()``).
        iterations: Levenberg–Marquardt steps of each fit (static).
        inlier_px: reprojection residual below which a correspondence is an inlier, pixels.
        scoring: RANSAC-KU's hypothesis scoring (``ransac.score_hypotheses``), static.
        unroll: static; the fixed-count loops (RANSAC's refits, the LM steps) written out.
        unroll_lm: static; the LM steps alone written out (None: as ``unroll``).
        lm_pass: static; the layout of the LM's pass over the points
            (``refine_pose_reprojection``).
        prior_adapt: None (static: off) or a value; > 0: the last fit's prior σ/z is
            max(the rule's σ, prior_adapt × ``depth_prior.robust_scale`` of the relative
            depth residuals at the inliers): a frame whose depth disagrees with its pixels
            gets a weaker prior.
        prior_adapt_center: static, ``robust_scale``'s centre (``"abs"`` or ``"mad"``).
        prior_probe_rel: > 0: those residuals are taken at a pose refitted with this
            σ/z (the pixels' pose, nearly), not at the first fit's (which follows the depth).
        depth_model: static; ``"scale"`` / ``"affine"``: the last fit's depth corrected by
            ``depth_prior.depth_nuisance`` fitted to the same residuals; ``"none"``.
        require_depth: ``ok`` also needs RANSAC-KU's verdict (a depth consensus). With False,
            a pixel-only fit started from ``prev`` counts when no depth is left; the loops keep
            True, so that a frame without depth holds the robot rather than steering it on a
            planar PnP that only its start pins down.

    Returns:
        ReprojectionEstimate; finite on every input.
    """
    from kpservo.geometry.ransac import ransac_kabsch

    P_ref, uv, z = jnp.asarray(P_ref), jnp.asarray(uv), jnp.asarray(z)
    valid = jnp.asarray(valid, bool)
    n = P_ref.shape[0]
    if P_ref.shape != (n, 3) or uv.shape != (n, 2) or z.shape != (n,) or valid.shape != (n,):
        raise ValueError(
            "P_ref must be (N, 3), uv (N, 2), z (N,), valid (N,); got "
            f"{P_ref.shape}, {uv.shape}, {z.shape}, {valid.shape}"
        )
    dtype = jnp.result_type(P_ref.dtype, uv.dtype, jnp.float32)
    intr = jnp.asarray(intr, dtype)[:4]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    noise = ReprojectionNoise.default() if noise is None else noise
    finite = (
        jnp.all(jnp.isfinite(P_ref), 1) & jnp.all(jnp.isfinite(uv), 1) & (P_ref[:, 2] > _MIN_Z_M)
    )
    valid = valid & finite
    has_z = valid & jnp.isfinite(z) & (z > 0)
    zc = jnp.where(has_z, z, 0.0).astype(dtype)
    uvc = jnp.where(valid[:, None], uv, 0.0).astype(dtype)
    Pc = jnp.where(valid[:, None], P_ref, 0.0).astype(dtype)
    Q = back_project_points(uvc, zc, fx, fy, cx, cy)

    ku = ransac_kabsch(
        key, Pc, Q, has_z, num_hypotheses=num_hypotheses, threshold=threshold,
        lo_iterations=lo_iterations, min_inliers=min_inliers, scoring=scoring, unroll=unroll,
    )  # fmt: skip
    if prev is None:
        prev, prev_ok = ku.pose, False
    prev_ok = (
        jnp.asarray(prev_ok, bool) & jnp.all(jnp.isfinite(prev.R)) & jnp.all(jnp.isfinite(prev.t))
    )
    second = Pose(
        jnp.where(prev_ok, jnp.asarray(prev.R, dtype), ku.pose.R.astype(dtype)),
        jnp.where(prev_ok, jnp.asarray(prev.t, dtype), ku.pose.t.astype(dtype)),
    )
    starts = Pose(
        jnp.stack([ku.pose.R.astype(dtype), second.R]),
        jnp.stack([ku.pose.t.astype(dtype), second.t]),
    )
    use1 = jnp.where(ku.ok, ku.inliers & has_z, valid)
    # The depth prior trusts the current depth as much as it deserves: the KU fit's 3-D
    # residual is what the two frames' depth errors make of ‖X − q‖ (mostly along the rays),
    # so it sets the prior's σ (twice it: the errors are correlated and partly static), between
    # 0.1 % and ``noise.depth_sigma_rel`` (the weakest) of z.
    w_in = (ku.inliers & has_z).astype(dtype)
    z_mean = jnp.sum(w_in * zc) / jnp.maximum(jnp.sum(w_in), 1.0)
    sigma_rel = jnp.where(
        ku.ok,
        jnp.clip(
            PRIOR_FROM_RESIDUAL * ku.rms / jnp.maximum(z_mean, _MIN_Z_M),
            1e-3,
            noise.depth_sigma_rel,
        ),
        noise.depth_sigma_rel,
    )  # fmt: skip
    noise = ReprojectionNoise(noise.sigma_px, sigma_rel.astype(dtype), noise.huber_px)
    unroll_lm = unroll if unroll_lm is None else unroll_lm
    fit = dict(
        noise=noise, iterations=iterations, min_points=4, unroll=bool(unroll_lm), lm_pass=lm_pass
    )
    r1 = refine_pose_reprojection(Pc, uvc, zc, use1, intr, starts, **fit)

    def residual_px(T: Pose) -> tuple[jnp.ndarray, jnp.ndarray]:
        X = rows_times(Pc, T.R) + T.t
        front = X[:, 2] > _MIN_Z_M
        uv_hat = project_points(X, fx, fy, cx, cy, z=jnp.where(front, X[:, 2], 1.0))
        return jnp.linalg.norm(uv_hat - uvc, axis=1), front

    r, front = residual_px(r1.pose)
    inl = valid & front & (r < inlier_px)
    zc2 = zc
    if prior_adapt is not None or depth_model != "none":
        probe_rel = jnp.asarray(prior_probe_rel, dtype)
        weak = ReprojectionNoise(noise.sigma_px, jnp.maximum(probe_rel, 1e-6), noise.huber_px)
        rp = refine_pose_reprojection(
            Pc, uvc, zc, inl, intr, Pose(r1.pose.R[None], r1.pose.t[None]),
            **dict(fit, noise=weak),
        )  # fmt: skip
        use_probe = (probe_rel > 0) & rp.ok
        probe = Pose(
            jnp.where(use_probe, rp.pose.R, r1.pose.R), jnp.where(use_probe, rp.pose.t, r1.pose.t)
        )
        e, e_ok = depth_prior.relative_depth_residuals(Pc, zc, inl & has_z, probe)
        if depth_model != "none":
            xy_n = jnp.stack([(uvc[:, 0] - cx) / fx, (uvc[:, 1] - cy) / fy], axis=1)
            f = depth_prior.depth_nuisance(e, e_ok, xy_n, depth_model)
            zc2 = jnp.where(has_z, zc * (1.0 + f), zc)
            e = jnp.where(e_ok, e - f, 0.0)
        if prior_adapt is not None:
            scale = depth_prior.robust_scale(e, e_ok, prior_adapt_center)
            k = jnp.asarray(prior_adapt, dtype)
            sig = jnp.maximum(noise.depth_sigma_rel, k * scale).astype(dtype)
            noise = ReprojectionNoise(noise.sigma_px, sig, noise.huber_px)
            fit = dict(fit, noise=noise)
    r2 = refine_pose_reprojection(
        Pc, uvc, zc2, inl, intr, Pose(r1.pose.R[None], r1.pose.t[None]), **fit
    )
    r, front = residual_px(r2.pose)
    inl = valid & front & (r < inlier_px)
    num = jnp.sum(inl).astype(jnp.int32)
    # A pose needs inliers that span at least a line's worth more than a point: the spread of
    # the inlier reference points across their principal line must be a noticeable share of
    # the spread along it (coincident or collinear sets leave the rotation about it free).
    wi = inl.astype(dtype)
    mu = jnp.sum(wi[:, None] * Pc, 0) / jnp.maximum(jnp.sum(wi), 1.0)
    D = (Pc - mu) * wi[:, None]
    inv_w = 1.0 / jnp.maximum(jnp.sum(wi), 1.0)
    cov = [[jnp.sum(D[:, a] * D[:, b]) * inv_w for b in range(3)] for a in range(3)]
    lam_max = sym3_eigvalsh(jnp.stack([jnp.stack(row) for row in cov]))[2]
    # The two smaller principal spreads together (trace − λ_max): exact to ~ε·λ_max, where
    # the closed form's middle eigenvalue alone is ~√ε·λ_max off when the two smaller ones
    # coincide, as they do for collinear points.
    spread_2 = cov[0][0] + cov[1][1] + cov[2][2] - lam_max
    spread = (spread_2 > 1e-4 * lam_max) & (lam_max > 1e-12)
    ok = r1.ok & r2.ok & (num >= jnp.maximum(min_inliers, 4)) & spread
    if require_depth:
        ok = ok & ku.ok
    R = jnp.where(ok, r2.pose.R, jnp.eye(3, dtype=dtype))
    t = jnp.where(ok, r2.pose.t, jnp.zeros(3, dtype))
    inl = inl & ok
    w = inl.astype(dtype)
    rms_px = jnp.sqrt(jnp.sum(w * r**2) / jnp.maximum(jnp.sum(w), 1.0))
    wz = w * has_z
    d3 = jnp.sum((Q - (rows_times(Pc, R) + t)) ** 2, axis=1)
    rms_m = jnp.sqrt(jnp.sum(wz * d3) / jnp.maximum(jnp.sum(wz), 1.0))
    return ReprojectionEstimate(
        Pose(R, t), inl, jnp.where(ok, num, 0), jnp.where(ok, rms_px, 0.0),
        jnp.where(ok, rms_m, 0.0), ku.pose, ku.ok, r1.start, ok,
    )  # fmt: skip


def ray_depth_samples(P_k, R, t, rays):
    """Reference-ray depths of one frame's points, mapped back by that frame's pose.

    P_k: (N, 3) points of frame k; (R, t): its pose (p_k = R p_0 + t); rays: (N, 3) the
    reference points' rays scaled to unit z (p_0 / z_0). X = Rᵀ (p_k − t) is frame k's reading
    of body point i in the reference camera; its parameter along ray i, s = X·r / r·r, is a
    z-depth sample of the reference point (``pipeline.identification.refine_reference_points``).
    NumPy in, NumPy out (float64); JAX in, JAX out. -> (N,) metres.
    """
    xp = jnp if isinstance(P_k, jax.Array) or isinstance(R, jax.Array) else __import__("numpy")
    X = (P_k - t) @ R  # row-wise Rᵀ (p − t)
    return xp.sum(X * rays, axis=-1) / xp.sum(rays * rays, axis=-1)
