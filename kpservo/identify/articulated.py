"""Identification for N links: the paper's configuration-space rule on every pair of rigid groups.

Input: 3-D keypoint tracks P (T, K, 3) metres in the camera frame with visibility (T, K), and the
commands U (T−1, m) that drove the sequence (u_k acts between frames k and k+1).

Method:

1. ``segment.segment_rigid_groups`` splits the keypoints into rigid groups (the static
   background one of them) and gives each group's pose G_g(k) = (R, t) relative to frame 0
   (RANSAC-KU per group per frame, refined under the anisotropic depth noise: ``refine``;
   p_k = R p_0 + t). A group that holds two bodies (two links whose relative motion is too
   small for the pairwise test, keypoint by keypoint; the static group too: a link sliding
   along the camera rays by a few depth-noise σ passes as background) is split in two
   (``split``) where the halves' relative motion has a dimension by the test of step 2.
2. Every pair (a, b) gives the relative motion Δ_k = G_a(k)⁻¹ G_b(k): b's frame-0 points mapped
   into a's frame-0 coordinates, i.e. the camera frame at frame 0, so axes come out in the
   camera frame directly. ``configspace.discover_config_space`` (the paper's rule, pivot
   compensated, the commands' R² test) gives its dimensions (d_r, d_t), both ways (a → b and
   b → a, each pivot on the moving group): the fewer, but rigid only when both ways say so.
3. The kinematic tree is the spanning tree of least total DoF (Prim over cost d_r + d_t, ties
   broken by the pair's residual off its active directions, in noise floors), rooted at the
   static background (the camera when no group is static). A rigid edge between two groups is
   one body found twice: they are merged, and steps 1–3 run again on the merged groups.
4. Per tree edge (parent → child, recomputed in that direction, or the reverse one's answer
   when that has fewer non-zero DoF): type "revolute" (d_r = 1, d_t = 0), "prismatic"
   (d_r = 0, d_t = 1), "rigid" (0, 0), else ``"r{d_r}t{d_t}"`` as found. Axis (unit, camera
   frame at frame 0): revolute, the principal axis-angle direction; prismatic, the principal
   displacement direction; sign fixed so that the component of largest magnitude is positive
   (``configspace._principal``). q is then the right-handed rotation of the child about +axis
   (radians), or its displacement along +axis (metres), relative to the parent and to frame 0
   (q = 0 at frame 0). A revolute joint's point on the axis line is the pivot of the pivot
   compensation (the child's material point that moves least, regularised toward the child's
   keypoint centroid along the axis). Then every revolute/prismatic joint is fitted again over
   all frames at once on the child's keypoints (``jointfit``: axis, point, q and the child's
   points under the depth-noise model, on the parent's motion as fitted along the tree), which
   keeps the sign of the axis.
5. q stacked over the joints (every active coordinate of each edge; one per revolute/prismatic
   joint) and M of q̇ = M u over all joints, Huber-robust least squares
   (``inputmap.fit_input_map_report``; the commands need not map one-to-one onto joints).

Errors (ValueError): wrong shapes; fewer keypoints than a group needs; nothing moves (from the
segmentation, or every pair of groups found rigid); a command whose motion nothing in view
shows (``min_command_t``).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from kpservo.identify.configspace import (
    DEFAULT_MIN_EXPLAINED,
    DEFAULT_RATIO_THRESHOLD,
    TRACKED_NOISE_FLOOR_R_RAD,
    ConfigSpace,
    discover_config_space,
)
from kpservo.identify.inputmap import InputMapFit, fit_input_map_report
from kpservo.identify.jointfit import fit_joint
from kpservo.identify.segment import (
    Segmentation,
    SegmentConfig,
    regroup,
    segment_rigid_groups,
)
from kpservo.identify.split import propose_split

# Translation floor of a pair's relative motion, 1 cm (the single-body default is 5 mm): the
# relative pose of two groups of 30–40 keypoints at 1 % depth noise (arm_rrr, seed 0) left
# 5.2 mm RMS of translation at a pivot 2 mm from the true axis line, which the 5 mm floor
# counted as a DoF; the prismatic joints of the chain worlds slide ≥ 2 cm RMS.
PAIR_NOISE_FLOOR_T_M = 1e-2


@dataclasses.dataclass(frozen=True)
class ArticulatedConfig:
    """Settings of ``identify_articulated`` (plain values).

    Attributes:
        segment: settings of the rigid-group segmentation.
        dt_s: command interval, seconds (M is in q units per second per command unit).
        ratio_threshold: the paper's σ_d / σ_{d+1} rank rule.
        noise_floor_t_m: RMS amplitude under which a translation direction is noise, metres.
        noise_floor_r_rad: same for rotation; the tracked-keypoint floor by default (relative
            poses of two noisy groups are noisier than one group's pose).
        min_explained: R² of a direction's increments on the commands for it to count as motion.
        min_common_frames: pairs co-visible (both poses ok) in fewer frames are not compared.
        joint_fit: refit each revolute/prismatic joint over all frames at once on the child's
            keypoints (``jointfit``).
        split: try to split every group in two, the static one included (``split``; kept
            where the halves move relative to each other).
        robust_fit: fit M with the Huber loss (``inputmap``'s IRLS): one bad pose puts two
            outliers tens of times the noise into q̇ (arm_rrr seed 3's last joint: a 0.40
            coupling to the first command in M by least squares, 0.011 with the Huber loss).
        min_command_t: a command whose effect on every joint coordinate has a t-statistic
            (|M_ij| / its standard error) under this is one whose motion nothing in view shows
            (a link that never shows, a dead actuator): ValueError, since such a joint cannot
            be servoed. None: no check.
    """

    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    dt_s: float = 1.0
    ratio_threshold: float = DEFAULT_RATIO_THRESHOLD
    noise_floor_t_m: float = PAIR_NOISE_FLOOR_T_M
    noise_floor_r_rad: float = TRACKED_NOISE_FLOOR_R_RAD
    min_explained: float = DEFAULT_MIN_EXPLAINED
    min_common_frames: int = 10
    joint_fit: bool = True
    split: bool = True
    robust_fit: bool = True
    min_command_t: float | None = 5.0

    def __post_init__(self) -> None:
        if not self.dt_s > 0:
            raise ValueError(f"ArticulatedConfig.dt_s={self.dt_s!r}: must be > 0")
        if self.min_common_frames < 3:
            raise ValueError(f"min_common_frames={self.min_common_frames!r}: must be >= 3")
        if self.min_command_t is not None and not self.min_command_t > 0:
            raise ValueError(f"min_command_t={self.min_command_t!r}: must be > 0 or None")


@dataclasses.dataclass(frozen=True)
class Joint:
    """One edge of the identified tree (parent → child nodes of ``ArticulatedModel``).

    Attributes:
        parent, child: node indices (0 = root).
        joint_type: "revolute", "prismatic", "rigid" or "r{d_r}t{d_t}" (module docstring).
        d_r, d_t: dimensions of the relative motion's configuration space.
        axis_cam: (3,) unit, camera frame at frame 0 (sign: module docstring); zeros when the
            type is neither revolute nor prismatic.
        point_cam: (3,) metres, a point on a revolute axis line; None otherwise.
        q: (T, d_t + d_r) the edge's active coordinates [q_t (m); q_r (rad)] per frame, 0 at
            frame 0 (revolute/prismatic: one column, signed as ``axis_cam``); NaN where invalid.
        valid: (T,) bool, frames where both poses are ok.
        residual: RMS off the active directions, in noise floors (translation + rotation).
        space: the edge's ``ConfigSpace``.
    """

    parent: int
    child: int
    joint_type: str
    d_r: int
    d_t: int
    axis_cam: np.ndarray
    point_cam: np.ndarray | None
    q: np.ndarray
    valid: np.ndarray
    residual: float
    space: ConfigSpace


@dataclasses.dataclass(frozen=True)
class ArticulatedModel:
    """What ``identify_articulated`` found.

    Attributes:
        segmentation: the rigid groups (``segment.Segmentation``).
        node_group: (G',) int, segmentation group of each tree node; −1 for the camera when no
            group is static (then node 0 is the camera, with identity poses).
        joints: tree edges in breadth-first order from the root (node 0).
        pair_dof: (G', G') int, d_r + d_t of every pair's relative motion (−1: not compared).
        pair_residual: (G', G') the tie-break residual (inf: not compared).
        q: (T, n) stacked joint coordinates (``Joint.q`` columns in ``joints`` order).
        q_joint: (n,) int, which joint each column of q belongs to.
        q_valid: (T,) bool, frames in which every joint is valid.
        M: (n, m) input map of q̇ = M u (q units per second per command unit).
        input_fit: the fit's diagnostics (``inputmap.InputMapFit``).
    """

    segmentation: Segmentation
    node_group: np.ndarray
    joints: list[Joint]
    pair_dof: np.ndarray
    pair_residual: np.ndarray
    q: np.ndarray
    q_joint: np.ndarray
    q_valid: np.ndarray
    M: np.ndarray
    input_fit: InputMapFit


def relative_poses(Ra, ta, Rb, tb) -> tuple[np.ndarray, np.ndarray]:
    """Δ_k = G_a(k)⁻¹ G_b(k): R (T, 3, 3), t (T, 3) of each -> (R_aᵀ R_b, R_aᵀ (t_b − t_a))."""
    R = np.einsum("kji,kjl->kil", Ra, Rb)
    t = np.einsum("kji,kj->ki", Ra, tb - ta)
    return R, t


def _check(P, visible, U, cfg: ArticulatedConfig):
    P = np.asarray(P, float)
    visible = np.asarray(visible)
    U = np.asarray(U, float)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"P must be (T, K, 3) metres, got shape {P.shape}")
    T, K = P.shape[:2]
    if visible.shape != (T, K) or visible.dtype != bool:
        raise ValueError(
            f"visible must be bool ({T}, {K}) like P, got {visible.dtype} {visible.shape}"
        )
    if U.ndim != 2 or U.shape[0] != T - 1:
        raise ValueError(f"U must be (T−1, m) = ({T - 1}, m) for {T} frames, got {U.shape}")
    if not np.all(np.isfinite(U)):
        raise ValueError("U must be finite")
    need = cfg.segment.min_group_size
    if K < need:
        raise ValueError(f"{K} keypoints: fewer than a rigid group needs ({need}; a pose needs 3)")
    if T < cfg.min_common_frames:
        raise ValueError(f"{T} frames: fewer than min_common_frames={cfg.min_common_frames}")
    return P, visible, U


def _pair_space(R, t, ok, U, c_ref, cfg: ArticulatedConfig) -> ConfigSpace:
    """The pair's configuration space (module docstring, step 2), with the revolute refit.

    The commands' R² test keeps pose noise out of the rotation rank, but with the commands the
    pivot is the point whose motion a constant input map explains best, and for a pure rotation
    that removes most of the signal: with ~3° per-frame rotation noise (1 % depth, 30–40
    keypoints a link) the pivot landed 2–5 cm off the axis and its circle read as one
    translational DoF. So when one rotational direction is found with translation beside it,
    the rotations are projected onto that axis (R̂_k = exp(a aᵀ log R_k), the off-axis part
    removed as a motion about the child's centroid, as ``discover_config_space`` does) and the
    space found again from (R̂, t̂) with the displacement pivot (the point that moves least,
    unbiased when nothing translates); the refit is kept when it needs fewer translations.
    """
    kw = dict(
        ratio_threshold=cfg.ratio_threshold,
        noise_floor_t=cfg.noise_floor_t_m,
        noise_floor_r=cfg.noise_floor_r_rad,
        ref_centroid=jnp.asarray(c_ref),
        valid=jnp.asarray(ok),
    )
    space = discover_config_space(
        jnp.asarray(R), jnp.asarray(t), inputs=jnp.asarray(U), min_explained=cfg.min_explained,
        **kw,
    )  # fmt: skip
    if space.d_r != 1 or space.d_t == 0:
        return space
    a = np.asarray(space.axes_r[:, 0], float)
    Rs = np.where(ok[:, None, None], R, np.eye(3))
    theta = Rotation.from_matrix(Rs).as_rotvec() @ a
    R_hat = Rotation.from_rotvec(theta[:, None] * a).as_matrix()
    t_hat = t + np.einsum("kij,j->ki", Rs - R_hat, c_ref)
    refit = discover_config_space(
        jnp.asarray(R_hat), jnp.asarray(t_hat), pivot_criterion="displacement", **kw
    )
    return refit if refit.d_r == 1 and refit.d_t < space.d_t else space


def _residual(space: ConfigSpace, cfg: ArticulatedConfig) -> float:
    """RMS off the active directions, each in its noise floor (the tie-break of step 3)."""
    rt = np.asarray(space.rms_t)[~np.asarray(space.mask_t)]
    rr = np.asarray(space.rms_r)[~np.asarray(space.mask_r)]
    return float(
        np.sqrt(np.sum(rt**2)) / cfg.noise_floor_t_m
        + np.sqrt(np.sum(rr**2)) / cfg.noise_floor_r_rad
    )


def _prim(dof: np.ndarray, res: np.ndarray, root: int) -> list[tuple[int, int]]:
    """Minimum spanning tree by Prim with lexicographic (DoF, residual) costs -> edges
    (parent, child) in the order added (breadth-first-like from ``root``)."""
    G = dof.shape[0]
    inside = {root}
    edges = []
    while len(inside) < G:
        best = None
        for a in inside:
            for b in range(G):
                if b in inside or dof[a, b] < 0:
                    continue
                key = (dof[a, b], res[a, b])
                if best is None or key < best[0]:
                    best = (key, a, b)
        if best is None:
            missing = sorted(set(range(G)) - inside)
            raise ValueError(f"groups {missing} are co-visible with no tree group in enough frames")
        inside.add(best[2])
        edges.append((best[1], best[2]))
    return edges


_ONE_DOF = ("revolute", "prismatic")


def _joint_type(d_r: int, d_t: int) -> str:
    return {(1, 0): "revolute", (0, 1): "prismatic", (0, 0): "rigid"}.get(
        (d_r, d_t), f"r{d_r}t{d_t}"
    )


def _both_ways(R, t, a, b, ok, U, c_a, c_b, cfg):
    """The pair's space from a → b and from b → a (reference point the moving group's
    centroid) -> (space a → b, space b → a)."""
    Rr, tr = relative_poses(R[a], t[a], R[b], t[b])
    Rv, tv = relative_poses(R[b], t[b], R[a], t[a])
    return _pair_space(Rr, tr, ok, U, c_b, cfg), _pair_space(Rv, tv, ok, U, c_a, cfg)


def _pair_dof(fwd: ConfigSpace, rev: ConfigSpace) -> int:
    """A pair's DoF from both directions: the fewer, except that rigid must hold both ways
    (one direction's pivot can hide a motion that the commands' R² test then misses)."""
    if min(fwd.d, rev.d) == 0:
        return max(fwd.d, rev.d)
    return min(fwd.d, rev.d)


def _make_joint(parent, child, R, t, ok, U, centroids, cfg, obs=None, motions=None) -> Joint:
    """The tree edge parent → child; with ``obs`` (the child's observations, ``_tree``) the
    joint is refitted by ``jointfit`` on the parent's motion in ``motions`` (node -> (R, t),
    updated with the child's). When the reverse direction explains the motion with fewer
    (non-zero) DoF and ``jointfit`` is on, its revolute/prismatic answer is the start (the
    same line in the frame-0 camera frame, q negated)."""
    Rr, tr = relative_poses(R[parent], t[parent], R[child], t[child])
    space, rev = _both_ways(R, t, parent, child, ok, U, centroids[parent], centroids[child], cfg)
    sign = 1.0
    if obs is not None and 0 < rev.d < space.d and _joint_type(rev.d_r, rev.d_t) in _ONE_DOF:
        space, sign = rev, -1.0
        Rr, tr = relative_poses(R[child], t[child], R[parent], t[parent])
    d_r, d_t = space.d_r, space.d_t
    kind = _joint_type(d_r, d_t)
    q6 = np.asarray(space.to_configs(jnp.asarray(Rr), jnp.asarray(tr)), float)
    q = sign * np.asarray(space.trim(jnp.asarray(q6)), float)
    q = np.where(ok[:, None], q, np.nan)
    axis, point = np.zeros(3), None
    if kind == "revolute":
        axis = np.asarray(space.axes_r[:, 0], float)
        point = np.asarray(space.pivot, float)
    elif kind == "prismatic":
        axis = np.asarray(space.axes_t[:, 0], float)
    if obs is not None and kind in _ONE_DOF:
        # the joint over all frames at once on the child's keypoints (``jointfit``)
        Pc, use, Xc = obs
        Ra, ta = motions.get(parent, (R[parent], t[parent]))
        axis, point, qc, motion = fit_joint(
            kind, Pc, use & ok[:, None], Ra, ta, Xc, axis, point, q[:, 0],
            cfg.segment.depth_sigma_rel, cfg.segment.lateral_sigma_m,
        )  # fmt: skip
        q = qc[:, None]
        if motion is not None:
            motions[child] = motion
    return Joint(parent, child, kind, d_r, d_t, axis, point, q, ok, _residual(space, cfg), space)


def identify_articulated(
    P: np.ndarray,
    visible: np.ndarray,
    U: np.ndarray,
    config: ArticulatedConfig | None = None,
) -> ArticulatedModel:
    """Kinematic tree, joints, q and M of an articulated scene from keypoint tracks.

    P: (T, K, 3) float metres, camera frame (invisible entries may hold anything);
    visible: (T, K) bool; U: (T−1, m) commands, u_k between frames k and k+1.
    -> ArticulatedModel (module docstring: method, sign convention). Raises ValueError for
    wrong shapes, fewer keypoints than a group needs, and a scene in which nothing moves.
    """
    cfg = config or ArticulatedConfig()
    P, visible, U = _check(P, visible, U, cfg)
    seg = segment_rigid_groups(P, visible, cfg.segment)
    if cfg.split:
        seg = _split_groups(P, visible, U, seg, cfg)
    while True:
        node_group, joints, dof, res = _tree(seg, P, visible, U, cfg)
        # a rigid edge between two groups: one body split in two; merge them and fit again
        rigid = [j for j in joints if j.joint_type == "rigid" and node_group[j.parent] >= 0]
        if not rigid or seg.num_groups <= 2:
            break
        labels = seg.labels.copy()
        for j in rigid:
            labels[labels == node_group[j.child]] = node_group[j.parent]
        seg = regroup(P, visible, labels, cfg.segment)
    if all(j.joint_type == "rigid" for j in joints):
        raise ValueError(
            "nothing moves: every pair of rigid groups has a 0-dimensional relative "
            "configuration space (no joint to identify)"
        )
    cols = [j.q for j in joints]
    q = np.concatenate(cols, axis=1)
    q_joint = np.concatenate([np.full(c.shape[1], i) for i, c in enumerate(cols)])
    q_valid = np.all(np.isfinite(q), axis=1)
    step_ok = q_valid[1:] & q_valid[:-1]
    fit = fit_input_map_report(
        jnp.asarray(np.where(q_valid[:, None], q, 0.0)), jnp.asarray(U), cfg.dt_s,
        valid=jnp.asarray(step_ok), robust=cfg.robust_fit,
    )  # fmt: skip
    M = np.asarray(fit.M, float)
    if cfg.min_command_t is not None:
        t_stat = command_t_statistics(q, step_ok, U, M, cfg.dt_s)
        unseen = np.flatnonzero(np.max(t_stat, axis=0) < cfg.min_command_t)
        if unseen.size:
            raise ValueError(
                f"commands {unseen.tolist()} move nothing in view (largest t-statistic of "
                f"their effect on the {q.shape[1]} identified joint coordinates "
                f"{np.round(np.max(t_stat, axis=0)[unseen], 2).tolist()} < min_command_t="
                f"{cfg.min_command_t}): a link that never shows, or an actuator that does "
                "nothing; its joint cannot be identified or servoed"
            )
    return ArticulatedModel(seg, node_group, joints, dof, res, q, q_joint, q_valid, M, fit)


def command_t_statistics(q, step_ok, U, M, dt_s: float) -> np.ndarray:
    """t-statistics (n_q, m) of the fitted map's entries on the steps ``step_ok`` (T−1,):
    |M_ij| over its least-squares standard error, with the residual of
    (q_{k+1} − q_k)/dt − M u_k per coordinate scaled robustly (1.4826 × its median absolute
    deviation: one bad pose makes two steps' residuals tens of times the rest, which an RMS
    would take for noise — arm_rrr seed 3's last joint: RMS 2.3 rad/s, MAD scale 0.45). Large
    for a command that moves coordinate i; about |N(0, 1)| for one that does not."""
    dq = (q[1:] - q[:-1])[step_ok] / dt_s
    Uo = np.asarray(U, float)[step_ok]
    res = dq - Uo @ M.T
    sigma = 1.4826 * np.median(np.abs(res - np.median(res, axis=0)), axis=0)  # (n_q,)
    gram_inv_diag = np.diag(np.linalg.pinv(Uo.T @ Uo))  # (m,)
    se = sigma[:, None] * np.sqrt(np.maximum(gram_inv_diag, 0.0))[None, :]
    return np.abs(M) / np.maximum(se, 1e-300)


def _split_groups(P, visible, U, seg: Segmentation, cfg: ArticulatedConfig, max_splits=4):
    """Groups that hold two bodies (the static one too: random chain 13's first link slides
    along the rays by ~4 depth-noise σ and joined the background), split
    (``split.propose_split``) where the two halves' relative motion has a dimension (the pair
    test of step 2, the commands' R² test included); a half of one body moves rigidly with the
    other and is kept whole."""
    tried: set = set()
    for _ in range(max_splits):
        sizes = np.bincount(seg.labels[seg.labels >= 0], minlength=seg.num_groups)
        for g in np.argsort(-sizes):
            key = tuple(np.flatnonzero(seg.labels == g))
            if key in tried:
                continue
            tried.add(key)
            prop = propose_split(P, visible, seg, int(g), cfg.segment)
            if prop is None:
                continue
            a, b, fa, fb = prop
            m = fa[2] & fb[2]
            if m.sum() < cfg.min_common_frames:
                continue
            Rr, tr = relative_poses(fa[0], fa[1], fb[0], fb[1])
            space = _pair_space(Rr, tr, m, U, np.nanmean(fb[3][b], axis=0), cfg)
            if space.d >= 1:
                labels = seg.labels.copy()
                labels[b] = seg.num_groups
                seg = regroup(P, visible, labels, cfg.segment)
                break
        else:
            return seg
    return seg


def _tree(seg: Segmentation, P, visible, U, cfg: ArticulatedConfig):
    """Steps 2–4 of the module docstring on a segmentation (the camera added as the root when
    no group is static) -> (node_group, joints, pair DoF, pair residuals)."""
    T = seg.R.shape[1]
    R, t, ok = seg.R, seg.t, seg.pose_ok
    centroids = np.array(
        [np.nanmean(seg.points0[seg.labels == g], axis=0) for g in range(seg.num_groups)]
    )
    node_group = np.arange(seg.num_groups)
    if not np.any(~seg.moving):  # no static group: the camera is the root
        R = np.concatenate([np.tile(np.eye(3), (1, T, 1, 1)), R])
        t = np.concatenate([np.zeros((1, T, 3)), t])
        ok = np.concatenate([np.ones((1, T), bool), ok])
        centroids = np.concatenate([np.zeros((1, 3)), centroids])
        node_group = np.concatenate([[-1], node_group])
    G = len(node_group)
    dof = np.full((G, G), -1)
    res = np.full((G, G), np.inf)
    for a in range(G):
        for b in range(a + 1, G):
            m = ok[a] & ok[b]
            if m.sum() < cfg.min_common_frames:
                continue
            fwd, rev = _both_ways(R, t, a, b, m, U, centroids[a], centroids[b], cfg)
            dof[a, b] = dof[b, a] = _pair_dof(fwd, rev)
            res[a, b] = res[b, a] = min(_residual(fwd, cfg), _residual(rev, cfg))
    edges = _prim(dof, res, root=0)
    obs = []
    for g in node_group:
        m = seg.labels == g
        use = visible[:, m] & np.isfinite(seg.points0[m, 0])[None]
        obs.append(None if g < 0 or not cfg.joint_fit else (P[:, m], use, seg.points0[m]))
    motions: dict = {}  # node -> its motion as fitted along the tree (``jointfit``)
    joints = [
        _make_joint(p, c, R, t, ok[p] & ok[c], U, centroids, cfg, obs[c], motions) for p, c in edges
    ]
    return node_group, joints, dof, res
