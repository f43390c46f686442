"""One joint fitted to the child's keypoints over all frames at once (NumPy float64).

``configspace`` finds a joint's axis from the relative poses Δ_k = G_a(k)⁻¹ G_b(k), one per
frame, each estimated on its own. Once the type is known the joint has few parameters shared
by every frame, so they are fitted here to the child's observations directly:

* revolute: p_ik = R_a(k) [Rot(a, θ_k) (x_i − c) + c] + t_a(k), with axis a (unit), a point c
  on the axis line and one angle θ_k per frame;
* prismatic: p_ik = R_a(k) (x_i + s_k e) + t_a(k), direction e (unit), displacement s_k;

x_i the child's frame-0 points and (R_a, t_a) the parent's poses (camera frame at frame 0,
both groups' gauge). The cost is Σ w r_ikᵀ Λ_ik r_ik under the anisotropic noise of the depth
(``refine.information``), weights Huber as in ``refine``. It is minimised by alternation:
Gauss–Newton on the per-frame coordinate (one scalar per frame, all frames at once), then on
the shared parameters (2 for the direction, 2 for the point across the axis; forward
differences). Started from ``configspace``'s answer, which it keeps when the cost does not
fall.
"""

from __future__ import annotations

import numpy as np

from kpservo.identify.refine import _exp, _weights, information


def _basis(a: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal columns across the unit vector a."""
    h = np.eye(3)[np.argmin(np.abs(a))]
    u = np.cross(a, h)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(a, u)], axis=1)


class _Problem:
    def __init__(self, P, use, Ra, ta, X, sigma_rel, sigma_lat, kind, huber=2.0, gate=5.0):
        self.P = np.where(use[..., None], np.nan_to_num(P), 0.0)
        self.use, self.Ra, self.ta, self.X, self.kind = use, Ra, ta, X, kind
        self.Lam = information(self.P, sigma_rel, sigma_lat)
        self.huber, self.gate = huber, gate

    def motion(self, a, c, q):
        """-> (M (T, 3, 3), n (T, 3)): the child's pose per frame, p = M x + n."""
        if self.kind == "revolute":
            Rq = _exp(q[:, None] * a)  # (T, 3, 3)
            return self.Ra @ Rq, np.einsum("kab,kb->ka", self.Ra, c - Rq @ c) + self.ta
        return self.Ra, np.einsum("kab,kb->ka", self.Ra, q[:, None] * a) + self.ta

    def predict(self, a, c, q):
        """a (3,) unit, c (3,), q (T,) -> (T, N, 3) predicted observations."""
        M, n = self.motion(a, c, q)
        return np.einsum("kab,nb->kna", M, self.X) + n[:, None]

    def step_points(self, a, c, q, w):
        """The child's frame-0 points, information-weighted under the joint's motion (their
        own frame-0 pose error would otherwise tilt the axis)."""
        M, n = self.motion(a, c, q)
        WL = w[..., None, None] * self.Lam
        A = np.einsum("kba,knbc,kcd->nad", M, WL, M)
        b = np.einsum("kba,knbc,knc->na", M, WL, self.P - n[:, None])
        has = np.sum(w > 0, axis=0) >= 2
        A = np.where(has[:, None, None], A, np.eye(3))
        Xn = np.linalg.solve(A, np.where(has[:, None], b, self.X)[..., None])[..., 0]
        self.X = np.where(has[:, None], Xn, self.X)

    def residual(self, a, c, q):
        return self.P - self.predict(a, c, q)

    def cost(self, a, c, q):
        """-> (truncated cost Σ min(m², gate²) over the used observations, Huber weights)."""
        r = self.residual(a, c, q)
        m2 = np.einsum("kni,knij,knj->kn", r, self.Lam, r)
        w = _weights(r, self.Lam, self.use, self.huber, self.gate)
        return float(np.sum(np.where(self.use, np.minimum(m2, self.gate**2), 0.0))), w

    def step_all(self, a, c, q, w, lam, h=1e-6):
        """One damped Gauss–Newton step on everything at once (shared parameters, q (T,),
        points X (N, 3)), with forward differences taken block-wise (each q_k acts on frame k
        alone, each x_i on keypoint i alone). -> (a, c, q, X) proposed."""
        T, N = self.use.shape
        ns = 4 if self.kind == "revolute" else 2
        X0 = self.X
        r0 = self.residual(a, c, q)
        Js = self.shared_jacobian(a, c, q, r0, h)  # (T, N, 3, ns)
        Jq = (self.residual(a, c, q + h) - r0) / -h  # (T, N, 3)
        Jx = []
        for d in range(3):
            self.X = X0 + h * np.eye(3)[d]
            Jx.append((self.residual(a, c, q) - r0) / -h)
        self.X = X0
        Jx = np.stack(Jx, -1)  # (T, N, 3, 3)
        WL = w[..., None, None] * self.Lam
        # normal equations over [shared, q, X], block by block
        n = ns + T + 3 * N
        H = np.zeros((n, n))
        g = np.zeros(n)
        S, Q, Xs = slice(0, ns), slice(ns, ns + T), slice(ns + T, n)
        LJs = np.einsum("knij,knjp->knip", WL, Js)
        LJq = np.einsum("knij,knj->kni", WL, Jq)
        LJx = np.einsum("knij,knjd->knid", WL, Jx)
        H[S, S] = np.einsum("knip,kniq->pq", Js, LJs)
        H[S, Q] = np.einsum("knip,kni->pk", Js, LJq)
        H[S, Xs] = np.einsum("knip,knid->pnd", Js, LJx).reshape(ns, 3 * N)
        H[Q, Q] = np.diag(np.einsum("kni,kni->k", Jq, LJq))
        H[Q, Xs] = np.einsum("kni,knid->knd", Jq, LJx).reshape(T, 3 * N)
        Hxx = np.einsum("knie,knid->ned", Jx, LJx)  # (N, 3, 3)
        idx = 3 * np.arange(N)[:, None] + np.arange(3)[None]
        H[ns + T + idx[:, :, None], ns + T + idx[:, None, :]] = Hxx
        H = np.triu(H) + np.triu(H, 1).T
        g[S] = np.einsum("knip,knij,knj->p", Js, WL, r0)
        g[Q] = np.einsum("kni,knij,knj->k", Jq, WL, r0)
        g[Xs] = np.einsum("knid,knij,knj->nd", Jx, WL, r0).reshape(3 * N)
        d = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
        z = np.zeros(4)
        z[:ns] = d[:ns]
        a2, c2 = self.params(a, c, z)
        return a2, c2, q + d[ns : ns + T], X0 + d[ns + T :].reshape(N, 3)

    def step_q(self, a, c, q, w, h=1e-4):
        r0 = self.residual(a, c, q)
        J = (self.residual(a, c, q + h) - r0) / -h  # d predict / dq, (T, N, 3)
        WL = w[..., None, None] * self.Lam
        H = np.einsum("kni,knij,knj->k", J, WL, J)
        g = np.einsum("kni,knij,knj->k", J, WL, r0)
        return q + np.where(H > 0, g / np.maximum(H, 1e-30), 0.0)

    def shared_jacobian(self, a, c, q, r0, h):
        """Forward-difference d predict / d z of the shared parameters (4 for a revolute
        joint, 2 for a prismatic one) at (a, c), given r0 = residual(a, c, q): (T, N, 3, n)."""
        J = []
        for i in range(4 if self.kind == "revolute" else 2):
            z = np.zeros(4)
            z[i] = h
            J.append((self.residual(*self.params(a, c, z), q) - r0) / -h)
        return np.stack(J, -1)

    def params(self, a, c, z):
        """Shared parameters z (4,) around (a, c) -> (a', c')."""
        B = _basis(a)
        a2 = a + B @ z[:2]
        a2 = a2 / np.linalg.norm(a2)
        return a2, c + B @ z[2:]

    def step_shared(self, a, c, q, w, h=1e-5):
        r0 = self.residual(a, c, q)
        J = self.shared_jacobian(a, c, q, r0, h)  # (T, N, 3, n)
        n = J.shape[-1]
        WL = w[..., None, None] * self.Lam
        H = np.einsum("knip,knij,knjq->pq", J, WL, J)
        g = np.einsum("knip,knij,knj->p", J, WL, r0)
        z = np.zeros(4)
        z[:n] = np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(n), g)
        return self.params(a, c, z)


def fit_joint(
    kind: str,
    P: np.ndarray,
    use: np.ndarray,
    Ra: np.ndarray,
    ta: np.ndarray,
    X: np.ndarray,
    axis: np.ndarray,
    point: np.ndarray | None,
    q: np.ndarray,
    sigma_rel: float,
    sigma_lat: float,
    iterations: int = 8,
):
    """kind "revolute" or "prismatic"; P (T, N, 3) the child's observations, use (T, N) which
    count; Ra, ta (T, 3, 3), (T, 3) the parent's motion (its points x ↦ Ra x + ta, frame 0 not
    necessarily the identity: a parent's own ``fit_joint`` motion); X (N, 3) the child's
    points, axis (3,) and point (3,) (revolute) in the camera frame at frame 0; q (T,) the
    starting coordinate (NaN where invalid).
    -> (axis, point, q, motion): axis and point in the camera frame at frame 0 (point None for
    prismatic), q relative to frame 0 (NaN where it was), motion (M (T, 3, 3), n (T, 3)) the
    child's fitted motion for its own children; the start unchanged and motion None when the
    cost does not fall or too little is seen.
    """
    valid = np.isfinite(q) & (use.sum(1) >= 3)
    if valid.sum() < 3 or not valid[0]:
        return axis, point, q, None
    use = use & valid[:, None]
    # into the parent's reference coordinates (x ↦ Ra_0 x + ta_0 is the frame-0 camera frame)
    R0, t0 = Ra[0], ta[0]
    a0 = R0.T @ np.asarray(axis, float)
    c0 = R0.T @ ((np.zeros(3) if point is None else np.asarray(point, float)) - t0)
    Xr = (np.nan_to_num(X) - t0) @ R0
    prob = _Problem(P, use, Ra, ta, Xr, sigma_rel, sigma_lat, kind)
    a, c, qq = a0, c0, np.where(valid, q, 0.0)
    start, w = prob.cost(a, c, qq)
    for _ in range(2):  # a good start for the joint steps: q per frame, then the points
        qq = prob.step_q(a, c, qq, w)
        _, w = prob.cost(a, c, qq)
    prob.step_points(a, c, qq, w)
    cur, w = prob.cost(a, c, qq)
    lam = 1e-3
    for _ in range(iterations):  # Levenberg–Marquardt on everything at once
        X_old = prob.X
        a2, c2, q2, X2 = prob.step_all(a, c, qq, w, lam)
        prob.X = X2
        new, w2 = prob.cost(a2, c2, q2)
        if new < cur:
            a, c, qq, cur, w, lam = a2, c2, q2, new, w2, lam * 0.3
        else:
            prob.X, lam = X_old, lam * 10
    end = cur
    if not end < start:
        return axis, point, q, None
    motion = prob.motion(a, c, qq)
    # the point on the axis nearest the starting one, the sign of the starting axis
    c = c + a * ((c0 - c) @ a)
    if a @ a0 < 0:
        a, qq = -a, -qq
    a_cam, c_cam = R0 @ a, R0 @ c + t0
    qq = qq - qq[0]  # relative to frame 0, as ``configspace`` gives it
    point_out = c_cam if kind == "revolute" else None
    return a_cam, point_out, np.where(valid, qq, np.nan), motion
