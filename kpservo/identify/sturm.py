"""Kinematic structure from part poses, after Sturm, Stachniss and Burgard (JAIR 2011, "A
Probabilistic Framework for Learning Kinematic Models of Articulated Objects"). A baseline,
written from the paper's description; pure NumPy float64 (SciPy for rotation logs).

Input: P parts' pose trajectories T_k = (R_k, t_k) over T frames in one common frame (the
camera's): absolute link poses T_cam_L(k), or the motions of ``identify.segment`` groups
(p_k = R_k p_0 + t_k, i.e. the group's frame is the frame-0 camera), with a validity mask.

1. Every pair (a, b) gives the relative trajectory Δ_k = T_a(k)⁻¹ T_b(k) (b in a's frame).
   Three models of it, each with a latent configuration q_k:
     rigid      Δ_k = (R0, t0)
     prismatic  Δ_k = (R0, t0 + q_k e)                     e unit, q_k metres
     revolute   Δ_k = (Rot(a, q_k) R0, c + Rot(a, q_k)(t0 − c))   a unit, c on the axis
   q_k is the projection of the observation onto the model (prismatic: e·(t_k − t0);
   revolute: the angle about a closest to R_k R0ᵀ in the Frobenius sense).
2. Observation model (the paper's): position residual e_p (3, m) and orientation residual
   e_o = log(R̂ᵀ R_k) (3, rad) Gaussian with σ_p, σ_o, mixed with a uniform outlier density at
   rate γ (estimated by EM). Each model is fitted robustly: RANSAC over minimal samples
   (1, 2, 2 frames) scored by the mixture likelihood, then alternating EM on γ and
   Levenberg–Marquardt on the inlier-weighted residuals.
3. Model selection per pair by BIC = −2 log L + k log n (n valid frames; k the paper's
   parameter counts 6, 9, 12 by default), plus ``latent_penalty`` per frame for the latent
   configuration of the articulated models (a departure: ``SturmConfig``). The pair's cost
   is its best BIC.
4. Structure: the minimum spanning tree over the pair costs (Prim), rooted at ``root``; each
   tree edge is refitted in the parent → child direction.

Axis sign convention: an edge's axis is reported in the camera frame at frame ``ref_frame``
and oriented so that its component of largest magnitude is positive; q then is the rotation
(right-handed) about, or displacement along, that +axis of the child relative to the parent.
The sign carries no information (the metrics ignore it).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

MODELS = ("rigid", "prismatic", "revolute")


@dataclasses.dataclass(frozen=True)
class SturmConfig:
    """Settings of the baseline (plain values).

    Attributes:
        sigma_pos_m: position noise σ_p of a relative pose, metres.
        sigma_rot_rad: orientation noise σ_o of a relative pose, radians.
        outlier_log_density: log of the uniform outlier density over (position, orientation)
            residual space; default: 1 m³ times the rotation-vector ball of radius π.
        num_params: BIC parameter counts k of (rigid, prismatic, revolute).
        latent_penalty: added to the BIC per frame for each model's latent configuration q_k
            (0 for rigid, 1 coordinate otherwise). q_k is fitted to one observation, so it
            absorbs that frame's noise along the model: without a charge a prismatic model
            always beats the rigid one on a still pair. BIC's log n assumes n observations
            per parameter; one observation per q_k gets AIC's 2 (in −2 log L units). 0 gives
            the paper's criterion.
        num_samples: RANSAC minimal samples per model.
        refine_rounds: EM/LM alternations after RANSAC.
        lm_iters: Levenberg–Marquardt iterations per round.
        seed: RANSAC sampling.
    """

    sigma_pos_m: float = 0.005
    sigma_rot_rad: float = 0.02
    outlier_log_density: float = -float(np.log(4.0 / 3.0 * np.pi**4))
    num_params: tuple[int, int, int] = (6, 9, 12)
    latent_penalty: float = 2.0
    num_samples: int = 60
    refine_rounds: int = 3
    lm_iters: int = 15
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("sigma_pos_m", "sigma_rot_rad"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SturmConfig.{name}={getattr(self, name)!r}: must be > 0")
        if len(self.num_params) != 3 or min(self.num_params) < 0:
            raise ValueError(f"SturmConfig.num_params={self.num_params!r}: three counts >= 0")
        if self.num_samples < 1:
            raise ValueError(f"SturmConfig.num_samples={self.num_samples!r}: must be >= 1")


@dataclasses.dataclass(frozen=True)
class PairModel:
    """One model fitted to a relative trajectory (all in the parent's frame).

    Attributes:
        joint_type: "rigid", "prismatic" or "revolute".
        R0: (3, 3), t0: (3,) metres: the relative pose at q = 0.
        axis: (3,) unit (prismatic: e; revolute: a); zeros for rigid.
        point: (3,) metres, on the revolute axis (c); t0 otherwise.
        q: (T,) latent configuration per frame (rad / m; 0 for rigid and invalid frames).
        loglik: data log-likelihood; bic: −2 loglik + k log n (+ the latent penalty);
        outlier_ratio: γ; n: frames.
    """

    joint_type: str
    R0: np.ndarray
    t0: np.ndarray
    axis: np.ndarray
    point: np.ndarray
    q: np.ndarray
    loglik: float
    bic: float
    outlier_ratio: float
    n: int


@dataclasses.dataclass(frozen=True)
class TreeEdge:
    """A joint of the learnt kinematic tree.

    Attributes:
        parent, child: part indices.
        joint_type: "rigid", "prismatic" or "revolute".
        axis_cam: (3,) unit axis in the camera frame at ``ref_frame`` (module docstring: sign);
            zeros for rigid.
        point_cam: (3,) metres: revolute, a point on the axis line; prismatic, the child
            origin at q = 0 (a point of the line it slides on); None for rigid.
        model: the edge's ``PairModel`` in the parent's frame (q signed as ``axis_cam``).
        bic: {joint type: BIC} of the three models of this edge.
    """

    parent: int
    child: int
    joint_type: str
    axis_cam: np.ndarray
    point_cam: np.ndarray | None
    model: PairModel
    bic: dict[str, float]


@dataclasses.dataclass(frozen=True)
class KinematicTree:
    """Attributes:
    edges: P − 1 ``TreeEdge`` in breadth-first order from the root.
    pair_cost: (P, P) best BIC per pair (symmetric, inf on the diagonal).
    pair_type: (P, P) object array, the best model's type per pair.
    """

    edges: list[TreeEdge]
    pair_cost: np.ndarray
    pair_type: np.ndarray


# --------------------------------------------------------------------------------------------
# Small geometry (vectorised over frames)
# --------------------------------------------------------------------------------------------


def _log(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-1])


def _exp(r: np.ndarray) -> np.ndarray:
    return (
        Rotation.from_rotvec(np.asarray(r, float).reshape(-1, 3))
        .as_matrix()
        .reshape(*np.shape(r)[:-1], 3, 3)
    )


def _rot_about(a: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(3,) unit axis, (T,) angles -> (T, 3, 3) right-handed rotations."""
    return _exp(np.asarray(theta)[:, None] * a)


def _tangent_basis(v: np.ndarray) -> np.ndarray:
    """(3,) unit -> (3, 2) orthonormal basis of the plane ⊥ v."""
    h = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(v, h)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(v, e1)], axis=1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-300)


# --------------------------------------------------------------------------------------------
# Models: parameters as a dict {R0, t0, axis, point}; prediction and residuals
# --------------------------------------------------------------------------------------------


def _latent(kind: str, p: dict, R: np.ndarray, t: np.ndarray, cfg) -> np.ndarray:
    if kind == "rigid":
        return np.zeros(len(t))
    if kind == "prismatic":
        return (t - p["t0"]) @ p["axis"]
    # Orientation: the angle about a closest to M = R_k R0ᵀ, maximising tr(Rot(a, θ)ᵀ M),
    # whose stationary point is θ = atan2(aᵀ vee(M − Mᵀ), tr M − aᵀ M a) (expand Rodrigues'
    # formula in the trace).
    a = p["axis"]
    M = R @ p["R0"].T
    skew = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], 1)
    th_o = np.arctan2(skew @ a, np.trace(M, axis1=1, axis2=2) - np.einsum("i,kij,j->k", a, M, a))
    # Position: the angle of t_k − c about a from t0 − c. The two are merged with the weights of
    # the whitened residuals to first order (r² / σ_p² and 1 / σ_o², r the radius), so that a
    # large radius lets the position decide (orientation noise times r would dominate e_p).
    u0 = p["t0"] - p["point"]
    u0 = u0 - (u0 @ a) * a
    uk = t - p["point"]
    uk = uk - np.outer(uk @ a, a)
    th_p = np.arctan2(np.cross(u0, uk) @ a, uk @ u0)
    w_p = (u0 @ u0) / cfg.sigma_pos_m**2
    w_o = 1.0 / cfg.sigma_rot_rad**2
    return th_o + w_p / (w_p + w_o) * np.angle(np.exp(1j * (th_p - th_o)))


def _predict(kind: str, p: dict, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = len(q)
    if kind == "rigid":
        return np.broadcast_to(p["R0"], (T, 3, 3)), np.broadcast_to(p["t0"], (T, 3))
    if kind == "prismatic":
        return np.broadcast_to(p["R0"], (T, 3, 3)), p["t0"] + q[:, None] * p["axis"]
    A = _rot_about(p["axis"], q)
    c = p["point"]
    return A @ p["R0"], c + np.einsum("kij,j->ki", A, p["t0"] - c)


def _residuals(kind: str, p: dict, R: np.ndarray, t: np.ndarray, cfg: SturmConfig):
    """-> (q (T,), whitened residuals (T, 6): [e_p / σ_p, e_o / σ_o])."""
    q = _latent(kind, p, R, t, cfg)
    Rh, th = _predict(kind, p, q)
    e_o = _log(np.swapaxes(Rh, 1, 2) @ R)
    return q, np.concatenate([(t - th) / cfg.sigma_pos_m, e_o / cfg.sigma_rot_rad], axis=1)


def _log_gauss(r: np.ndarray, cfg: SturmConfig) -> np.ndarray:
    norm = (
        3 * np.log(2 * np.pi * cfg.sigma_pos_m**2) / 2
        + 3 * np.log(2 * np.pi * cfg.sigma_rot_rad**2) / 2
    )
    return -0.5 * np.sum(r * r, axis=1) - norm


def _mixture(lg: np.ndarray, gamma: float, cfg: SturmConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame log p under the inlier/outlier mixture and the inlier responsibilities."""
    li = np.log1p(-gamma) + lg
    lo = np.full_like(lg, np.log(gamma) + cfg.outlier_log_density)
    m = np.maximum(li, lo)
    lp = m + np.log(np.exp(li - m) + np.exp(lo - m))
    return lp, np.exp(li - lp)


def _em_gamma(lg: np.ndarray, cfg: SturmConfig, gamma: float = 0.1, iters: int = 20):
    for _ in range(iters):
        _, w = _mixture(lg, gamma, cfg)
        gamma = float(np.clip(1.0 - w.mean(), 1e-4, 0.5))
    lp, w = _mixture(lg, gamma, cfg)
    return gamma, float(lp.sum()), w


def _perturb(kind: str, p: dict, d: np.ndarray) -> dict:
    """Local chart: rotation, translation, then axis (2) and axis point (2) tangents."""
    out = {"R0": _exp(d[:3]) @ p["R0"], "t0": p["t0"] + d[3:6], "axis": p["axis"]}
    out["point"] = p["point"]
    if kind in ("prismatic", "revolute"):
        out["axis"] = _unit(p["axis"] + _tangent_basis(p["axis"]) @ d[6:8])
    if kind == "revolute":
        out["point"] = p["point"] + _tangent_basis(p["axis"]) @ d[8:10]
    return out


_CHART_DIM = {"rigid": 6, "prismatic": 8, "revolute": 10}


def _lm(kind, p, R, t, w, cfg: SturmConfig) -> dict:
    """Levenberg–Marquardt on Σ w_k |r_k|² over the local chart (numeric Jacobian)."""
    sw = np.sqrt(w)[:, None]

    def f(params):
        return (_residuals(kind, params, R, t, cfg)[1] * sw).ravel()

    r = f(p)
    cost = r @ r
    lam = 1e-3
    dim, h = _CHART_DIM[kind], 1e-6
    for _ in range(cfg.lm_iters):
        J = np.empty((r.size, dim))
        for j in range(dim):
            e = np.zeros(dim)
            e[j] = h
            J[:, j] = (f(_perturb(kind, p, e)) - f(_perturb(kind, p, -e))) / (2 * h)
        H, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(8):
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), -g)
            cand = _perturb(kind, p, step)
            rc = f(cand)
            if rc @ rc < cost:
                p, r, cost, lam, improved = cand, rc, rc @ rc, max(lam / 3, 1e-9), True
                break
            lam *= 4
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    return p


def _hypothesis(kind: str, R, t, i: int, j: int, cfg: SturmConfig) -> dict | None:
    """Model from frames i (and j): None where the pair is degenerate for the model."""
    p = {"R0": R[i], "t0": t[i], "axis": np.zeros(3), "point": t[i]}
    if kind == "rigid":
        return p
    if kind == "prismatic":
        d = t[j] - t[i]
        if np.linalg.norm(d) < 3 * cfg.sigma_pos_m:
            return None
        return {**p, "axis": _unit(d)}
    A = R[j] @ R[i].T
    r = _log(A)
    if np.linalg.norm(r) < 3 * cfg.sigma_rot_rad:
        return None
    # t_j = c + A (t_i − c)  =>  (I − A) c = t_j − A t_i: rank 2, the min-norm c is ⊥ the axis
    c = np.linalg.lstsq(np.eye(3) - A, t[j] - A @ t[i], rcond=1e-10)[0]
    return {**p, "axis": _unit(r), "point": c}


def fit_model(
    kind: str, R: np.ndarray, t: np.ndarray, config: SturmConfig | None = None
) -> PairModel:
    """Fit one model (``MODELS``) to a relative trajectory R (T, 3, 3), t (T, 3) metres
    (the child in the parent's frame; only valid frames): RANSAC, then EM/LM (module
    docstring). A model that no minimal sample supports (a prismatic fit to a still pair)
    falls back to the rigid hypothesis with a zero axis direction."""
    cfg = config or SturmConfig()
    if kind not in MODELS:
        raise ValueError(f"unknown model {kind!r}; expected one of {MODELS}")
    R, t = np.asarray(R, float), np.asarray(t, float)
    n = len(t)
    if R.shape != (n, 3, 3) or t.shape != (n, 3) or n < 2:
        raise ValueError(f"need R (T, 3, 3) and t (T, 3) with T >= 2, got {R.shape}, {t.shape}")
    rng = np.random.default_rng([cfg.seed, MODELS.index(kind)])
    best, best_ll = None, -np.inf
    for _ in range(cfg.num_samples if kind != "rigid" else min(cfg.num_samples, n)):
        i, j = rng.choice(n, 2, replace=False)
        p = _hypothesis(kind, R, t, int(i), int(j), cfg)
        if p is None:
            continue
        ll = _mixture(_log_gauss(_residuals(kind, p, R, t, cfg)[1], cfg), 0.1, cfg)[0].sum()
        if ll > best_ll:
            best, best_ll = p, ll
    if best is None:  # no sample moves enough for this model: it is the rigid one at best
        best = _hypothesis("rigid", R, t, 0, 0, cfg)
        best["axis"] = np.array([1.0, 0.0, 0.0])
    gamma = 0.1
    for _ in range(cfg.refine_rounds):
        gamma, _, w = _em_gamma(_log_gauss(_residuals(kind, best, R, t, cfg)[1], cfg), cfg, gamma)
        best = _lm(kind, best, R, t, w, cfg)
    q, res = _residuals(kind, best, R, t, cfg)
    gamma, ll, _ = _em_gamma(_log_gauss(res, cfg), cfg, gamma)
    k = cfg.num_params[MODELS.index(kind)]
    latent = 0.0 if kind == "rigid" else cfg.latent_penalty * n
    axis = best["axis"] if kind != "rigid" else np.zeros(3)
    point = best["point"] if kind == "revolute" else best["t0"]
    return PairModel(
        kind, best["R0"], best["t0"], axis, point, q, ll, -2 * ll + k * np.log(n) + latent,
        gamma, n,
    )  # fmt: skip


def _relative(R, t, valid, a: int, b: int):
    m = valid[a] & valid[b]
    Ra = R[a, m]
    Rr = np.swapaxes(Ra, 1, 2) @ R[b, m]
    tr = np.einsum("kji,kj->ki", Ra, t[b, m] - t[a, m])
    return Rr, tr, m


def fit_pair(R_a, t_a, R_b, t_b, config: SturmConfig | None = None) -> dict[str, PairModel]:
    """Part trajectories (T, 3, 3), (T, 3) of a parent a and child b (common frame) -> the
    three models of b relative to a, by type."""
    R = np.stack([np.asarray(R_a, float), np.asarray(R_b, float)])
    t = np.stack([np.asarray(t_a, float), np.asarray(t_b, float)])
    Rr, tr, _ = _relative(R, t, np.ones(t.shape[:2], bool), 0, 1)
    return {kind: fit_model(kind, Rr, tr, config) for kind in MODELS}


def _prim(cost: np.ndarray, root: int) -> list[tuple[int, int]]:
    """Minimum spanning tree of a dense symmetric cost matrix, as (parent, child) edges in
    the order Prim adds them from ``root`` (so parents always precede their children)."""
    P = len(cost)
    in_tree = np.zeros(P, bool)
    in_tree[root] = True
    best = cost[root].copy()
    parent = np.full(P, root)
    edges = []
    for _ in range(P - 1):
        cand = np.where(in_tree, np.inf, best)
        v = int(np.argmin(cand))
        edges.append((int(parent[v]), v))
        in_tree[v] = True
        closer = cost[v] < best
        parent[closer] = v
        best = np.minimum(best, cost[v])
    return edges


def learn_kinematic_tree(
    R: np.ndarray,
    t: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    root: int = 0,
    ref_frame: int = 0,
    config: SturmConfig | None = None,
) -> KinematicTree:
    """Kinematic tree of P parts from their trajectories R (P, T, 3, 3), t (P, T, 3) metres
    in one common frame (the camera's), valid (P, T) bool (default all). Pairs co-visible in
    fewer than 3 frames get infinite cost. ``ref_frame`` (valid for every parent) is the frame
    in which the edges' axes are reported. Module docstring: method and sign convention.

    Note: BIC values of pairs with different numbers of co-visible frames are compared as
    they are (the paper does the same); give full tracks where possible.
    """
    cfg = config or SturmConfig()
    R, t = np.asarray(R, float), np.asarray(t, float)
    P, T = t.shape[:2]
    if R.shape != (P, T, 3, 3) or t.shape != (P, T, 3) or P < 2:
        raise ValueError(f"need R (P, T, 3, 3), t (P, T, 3) with P >= 2; got {R.shape}, {t.shape}")
    valid = np.ones((P, T), bool) if valid is None else np.asarray(valid, bool)
    if valid.shape != (P, T):
        raise ValueError(f"valid must be ({P}, {T}), got {valid.shape}")
    if not 0 <= root < P:
        raise ValueError(f"root={root} is not a part index (P = {P})")
    cost = np.full((P, P), np.inf)
    kinds = np.full((P, P), None, dtype=object)
    fits: dict[tuple[int, int], dict[str, PairModel]] = {}
    for a in range(P):
        for b in range(a + 1, P):
            Rr, tr, m = _relative(R, t, valid, a, b)
            if m.sum() < 3:
                continue
            fits[a, b] = {k: fit_model(k, Rr, tr, cfg) for k in MODELS}
            k_best = min(MODELS, key=lambda k: fits[a, b][k].bic)
            cost[a, b] = cost[b, a] = fits[a, b][k_best].bic
            kinds[a, b] = kinds[b, a] = k_best
    edges = []
    for parent, child in _prim(cost, root):
        if not np.isfinite(cost[parent, child]):
            raise ValueError(f"part {child} is co-visible with no tree part in >= 3 frames")
        if parent < child:
            models = fits[parent, child]
        else:
            Rr, tr, _ = _relative(R, t, valid, parent, child)
            models = {k: fit_model(k, Rr, tr, cfg) for k in MODELS}
        kind = min(MODELS, key=lambda k: models[k].bic)
        edges.append(_edge(parent, child, kind, models, R, t, valid, ref_frame))
    return KinematicTree(edges, cost, kinds)


def _edge(parent, child, kind, models, R, t, valid, ref_frame) -> TreeEdge:
    if not valid[parent, ref_frame]:
        raise ValueError(f"ref_frame {ref_frame} is not valid for part {parent}")
    m = models[kind]
    Rp, tp = R[parent, ref_frame], t[parent, ref_frame]
    if kind == "rigid":
        axis, point = np.zeros(3), None
    else:
        axis = Rp @ m.axis
        point = Rp @ m.point + tp
        if axis[np.argmax(np.abs(axis))] < 0:  # the sign convention of the module docstring
            axis = -axis
            m = dataclasses.replace(m, axis=-m.axis, q=-m.q)
    return TreeEdge(parent, child, kind, axis, point, m, {k: models[k].bic for k in MODELS})
