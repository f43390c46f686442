"""The per-rollout loop baseline of ``scripts/bench_rollouts.py``: one world at a time in plain
Python, doing the same work as one engine world per control step (MuJoCo CPU stepping of the
same MJCF, a NumPy twin of the observation model, NumPy RANSAC-Kabsch vectorised over
hypotheses with the same H, LO refits and final refit, the configuration map and the PD)."""

from __future__ import annotations

import math
import statistics
import time

import mujoco
import numpy as np

from kpservo.geometry.pinhole import project_points


def _so3_log_np(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    th = math.acos(c)
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sin(th)
    return w * (th / s) if s > 1e-6 else w


def _kabsch_np(P: np.ndarray, Q: np.ndarray, w: np.ndarray):
    """Weighted Kabsch (Umeyama, SVD with the det correction). P, Q: (N, 3), w: (N,)."""
    ws = w.sum()
    if ws <= 0:
        return np.eye(3), np.zeros(3), False
    wn = w / ws
    pb, qb = wn @ P, wn @ Q
    H = ((Q - qb) * wn[:, None]).T @ (P - pb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ np.diag([1.0, 1.0, d]) @ Vt
    return R, qb - R @ pb, (w > 0).sum() >= 3


def ransac_np(rng, P, Q, valid, H, tau, lo_iterations=2, min_inliers=6):
    """NumPy RANSAC-KU vectorised over hypotheses (minimal 3-point samples, batched SVD fits,
    MSAC scoring of all H × N residuals at once, LO refits, final refit)."""
    idx_valid = np.flatnonzero(valid)
    n = idx_valid.size
    if n < 3:
        return np.eye(3), np.zeros(3), False, 0
    u = rng.random((H, 3))
    a = (u[:, 0] * n).astype(int)
    b = (u[:, 1] * (n - 1)).astype(int)
    b += b >= a
    c = (u[:, 2] * (n - 2)).astype(int)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c += c >= lo
    c += c >= hi
    idx = idx_valid[np.stack([a, b, c], 1)]  # (H, 3)
    p, q = P[idx], Q[idx]  # (H, 3, 3)
    pb, qb = p.mean(1), q.mean(1)
    Hm = np.einsum("hki,hkj->hij", q - qb[:, None], p - pb[:, None])
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    Rh = U @ Vt
    th = qb - np.einsum("hij,hj->hi", Rh, pb)
    Pv, Qv = P[idx_valid], Q[idx_valid]
    r2 = np.sum((np.einsum("hij,nj->hni", Rh, Pv) + th[:, None] - Qv[None]) ** 2, axis=2)
    tau2 = tau * tau
    cost = np.minimum(r2, tau2).sum(1)
    best = int(np.argmin(cost))
    R, t, best_cost = Rh[best], th[best], cost[best]
    ok = True
    for _ in range(lo_iterations + 1):
        r2 = np.sum((Pv @ R.T + t - Qv) ** 2, axis=1)
        inl = (r2 < tau2).astype(float)
        R2, t2, ok = _kabsch_np(Pv, Qv, inl)
        c2 = np.minimum(np.sum((Pv @ R2.T + t2 - Qv) ** 2, axis=1), tau2).sum()
        if ok and c2 <= best_cost:
            R, t, best_cost = R2, t2, c2
    r2 = np.sum((Pv @ R.T + t - Qv) ** 2, axis=1)
    num = int((r2 < tau2).sum())
    ok = ok and num >= max(min_inliers, 3)
    return (R, t, True, num) if ok else (np.eye(3), np.zeros(3), False, 0)


class LoopBaseline:
    """One world at a time: MuJoCo CPU + NumPy observation, RANSAC, configuration, PD."""

    def __init__(self, engine, ident, params, index: int = 0, seed: int = 0):
        cfg = engine.config
        self.cfg = cfg
        self.model = engine.world.mj_model
        self.data = mujoco.MjData(self.model)
        self.body_id = engine.world.body_id
        g = lambda x: np.asarray(x[index], np.float64)
        self.R_cw, self.t_cw = g(ident.T_cam_W.R), g(ident.T_cam_W.t)
        self.pts = g(ident.body_points)
        self.P0, self.valid0 = g(ident.P0), np.asarray(ident.valid0[index])
        sp = ident.space
        self.axes_t, self.axes_r = g(sp.axes_t), g(sp.axes_r)
        self.mask = np.concatenate([np.asarray(sp.mask_t[index]), np.asarray(sp.mask_r[index])])
        self.pivot = g(sp.pivot)
        self.M_inv = np.linalg.inv(g(ident.M))
        self.intr = np.asarray(engine.observer.intr, np.float64)
        pr = params.profile
        self.sigma_px = float(pr.pixel_sigma_px)
        self.sigma_z = float(pr.depth_sigma_rel)
        self.outlier_rate = float(pr.outlier_rate)
        self.outlier_radius = float(pr.outlier_radius_px)
        self.dropout = float(pr.dropout_rate)
        self.kp, self.kd = float(params.kp), float(params.kd)
        self.tau = float(params.ransac_threshold_m)
        self.rng = np.random.default_rng(seed)
        self.slots = list(cfg.actuator_slots)
        w = cfg.world
        self.bar, self.stem, self.th = w.bar_size_m, w.stem_size_m, w.thickness_m
        jr = engine.world.joint_range
        self.q_goal = np.zeros(6)
        self.data.qpos[:] = self.rng.uniform(0.5 * jr[:, 0], 0.5 * jr[:, 1])
        mujoco.mj_forward(self.model, self.data)
        self.prev_q = np.zeros(6)
        self.deriv = np.zeros(6)
        self.started = False

    def _pose(self):
        R_wb = self.data.xmat[self.body_id].reshape(3, 3)
        t_wb = self.data.xpos[self.body_id]
        return self.R_cw @ R_wb, self.R_cw @ t_wb + self.t_cw

    def observe(self):
        """NumPy twin of the observation model (pixel noise, outliers, depth at the reported
        pixel from the top face or background plane, depth noise ∝ z, dropouts)."""
        R, t = self._pose()
        fx, fy, cx, cy, W, Hh = self.intr
        n = len(self.pts)
        X = self.pts @ R.T + t
        uv = project_points(X, fx, fy, cx, cy)
        uv += self.sigma_px * self.rng.standard_normal((n, 2))
        out = self.rng.random(n) < self.outlier_rate
        ang = self.rng.random(n) * 2 * np.pi
        rad = np.sqrt(9.0 + self.rng.random(n) * (self.outlier_radius**2 - 9.0))
        uv[out] += rad[out, None] * np.stack([np.cos(ang[out]), np.sin(ang[out])], 1)
        uv[:, 0] = np.clip(uv[:, 0], 0, W - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, Hh - 1)
        d = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(n)], 1)
        nrm = R[:, 2]
        nd = d @ nrm
        z_top = (nrm @ (nrm * self.th + t)) / nd
        z_bg = (nrm @ t) / nd
        hit = (d * z_top[:, None] - t) @ R
        bw, bh = self.bar
        sw, sh = self.stem
        on_bar = (np.abs(hit[:, 0]) <= bw / 2) & (np.abs(hit[:, 1]) <= bh / 2)
        on_stem = (
            (np.abs(hit[:, 0]) <= sw / 2) & (hit[:, 1] <= -bh / 2) & (hit[:, 1] >= -bh / 2 - sh)
        )
        z = np.where(on_bar | on_stem, z_top, z_bg)
        z = z * (1 + self.sigma_z * self.rng.standard_normal(n))
        valid = (self.rng.random(n) >= self.dropout) & (z > 0)
        return d * z[:, None], valid

    def step(self):
        cfg = self.cfg
        P, valid = self.observe()
        R, t, ok, _ = ransac_np(
            self.rng, self.P0, P, valid & self.valid0, cfg.num_hypotheses, self.tau,
            cfg.ransac_lo_iterations, cfg.ransac_min_inliers,
        )  # fmt: skip
        tau = t + R @ self.pivot - self.pivot
        q = np.where(
            self.mask, np.concatenate([self.axes_t.T @ tau, self.axes_r.T @ _so3_log_np(R)]), 0
        )
        if not ok and self.started:
            q = self.prev_q
        e = np.where(self.mask, self.q_goal - q, 0)
        de = -(q - self.prev_q) if self.started else np.zeros(6)
        a = cfg.derivative_alpha
        self.deriv = a * self.deriv + (1 - a) * de if self.started else np.zeros(6)
        u6 = self.M_inv @ (self.kp * e + self.kd * self.deriv) / cfg.dt_s
        self.prev_q, self.started = q, True
        u = np.clip(u6[self.slots], -np.array(cfg.u_max), np.array(cfg.u_max))
        self.data.ctrl[:] = u
        self.data.qvel[:] = u
        for _ in range(cfg.substeps):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)


def bench_baseline(engine, ident, params, steps: int, repeats: int) -> dict:
    rates = []
    for r in range(repeats + 1):  # the first is a warm-up
        base = LoopBaseline(engine, ident, params, index=r % ident.P0.shape[0], seed=r)
        t0 = time.perf_counter()
        for _ in range(steps):
            base.step()
        if r:
            rates.append(steps / (time.perf_counter() - t0))
    return {"steps_per_s": statistics.median(rates), "steps": steps, "repeats": repeats}
