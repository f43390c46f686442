"""Rigid-group segmentation of 3-D keypoint tracks (groundwork for articulated mechanisms).

Input: tracks P (T, N, 3) metres in the camera frame with visibility (T, N), as the paper's
identification stage extracts them (Section II-A), of a scene in which several rigid bodies
move (the links of a serial chain, the static background being one more). Output: a group per
keypoint, the number of groups (not given in advance) and every group's pose in every frame
relative to frame 0 (p_k = R_k p_0 + t_k, the pose convention of the whole project).

Method:

1. Pairwise rigidity (``rigidity``): on the keypoints seen in at least ``core_fraction`` of the
   frames, the share of co-visible frames in which a pair's distance leaves its median by more
   than ``gate`` noise standard deviations (depth noise σ z along the ray, first order), with
   gross outliers removed first (``rigidity.clean_outliers``). Average-linkage clustering of
   that share (merge while the mean over cross pairs ≤ ``link_threshold``) proposes the groups;
   how many there are follows from the threshold, not from a given count.
2. Per group, RANSAC-KU (``geometry.ransac_kabsch``, vmapped over frames) on its members gives
   the poses; each member's frame-0 position is then re-estimated as the median of its
   back-mapped observations R_kᵀ (p_k − t_k) and the poses fitted again (the noise of frame 0
   alone would otherwise sit in every pose), gauge fixed so that frame 0 is the identity.
3. Every keypoint is scored against every group's motion (and against no motion at all): the
   share of its frames in which the Mahalanobis residual under the anisotropic noise
   Σ = σ² p pᵀ + σ_l² I (depth along the ray; σ_l lateral, measured on the group's own
   members) is below ``fit_gate``; it joins the group of least truncated cost among those
   that explain ``accept_fraction`` of its frames, else it is unassigned (−1). This also labels
   the short tracks left out of step 1. Groups of fewer than ``min_group_size`` keypoints are
   dissolved; groups that explain each other's members are merged (one motion); keypoints that
   fit nothing are clustered again and may found new groups. Steps 2–3 repeat to a fixed point.

The sequential fit-and-reassign of steps 2–3 is the multi-model RANSAC idea (E. Vincent and
R. Laganière, "Detecting planar homographies in an image pair", ISPA 2001; sequential RANSAC),
with the pairwise rigidity of step 1 in place of random proposals.

Decisions: a scene in which nothing moves (all keypoints explained by the identity motion) is a
``ValueError`` ("nothing moves"), as the feature's specification asks; one moving group without
background is a valid answer (num_groups = 1). A set of ≥ 2 mutually rigid keypoints left over
at the end, smaller than ``min_group_size``, joins the group whose motion explains most of its
frames when that is a majority (``_absorb_small``); one that moves like no group is a
``ValueError`` (a pose needs 3 points): the scene has more groups than its keypoints support.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from kpservo.geometry.ransac import ransac_kabsch
from kpservo.identify import refine, rigidity

_CHI2_2_Q25 = 0.575364  # −2 ln 0.75: lower quartile of χ² with 2 degrees of freedom


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    """Settings of ``segment_rigid_groups`` (plain values).

    Attributes:
        depth_sigma_rel: std of the depth noise as a fraction of z (0.02 = OAK-D, as
            ``sim.observe``); the noise is along each keypoint's ray.
        lateral_sigma_m: floor of the lateral (pixel) noise, metres.
        gate: pairwise test, in standard deviations of a distance.
        link_threshold: groups merge while the mean exceedance share between them is ≤ this.
        core_fraction: keypoints seen in at least this share of the frames propose groups.
        min_common: pairs co-visible in fewer frames are not compared.
        min_frames: keypoints seen in fewer frames stay unassigned (−1).
        min_group_size: fewest keypoints of a group (≥ 3: a pose needs 3).
        fit_gate: per-frame Mahalanobis distance under which a keypoint fits a motion.
        accept_fraction: share of a keypoint's frames that a motion must fit.
        merge_fraction: two groups merge when each explains this share of the other's members.
        num_hypotheses: RANSAC minimal samples per frame.
        min_pose_inliers: a group's pose in a frame needs this many inliers (the paper's 6;
            a group with fewer members needs all of them, and never fewer than 3): any three
            keypoints that move rigidly together fit a pose, so with 3 the pose of a link
            hidden but for three keypoints of its neighbour that its group wrongly holds is
            the neighbour's motion (random chain 0: a 90° pose error in a frame where the
            link showed 3 keypoints).
        max_rounds: fit–reassign rounds (steps 2–3 of the module docstring).
        seed: base of the RANSAC keys.
        refine: refine the final poses under the anisotropic noise model (``refine``).
    """

    depth_sigma_rel: float = 0.02
    lateral_sigma_m: float = 0.002
    gate: float = 3.0
    link_threshold: float = 0.15
    core_fraction: float = 0.5
    min_common: int = 10
    min_frames: int = 5
    min_group_size: int = 3
    fit_gate: float = 3.5
    accept_fraction: float = 0.7
    merge_fraction: float = 0.8
    num_hypotheses: int = 128
    min_pose_inliers: int = 6
    max_rounds: int = 6
    seed: int = 0
    refine: bool = True

    def __post_init__(self) -> None:
        if not self.depth_sigma_rel >= 0 or not self.lateral_sigma_m > 0:
            raise ValueError("depth_sigma_rel must be >= 0 and lateral_sigma_m > 0")
        if self.min_pose_inliers < 3:
            raise ValueError(f"min_pose_inliers must be >= 3, got {self.min_pose_inliers}")
        if self.min_group_size < 3:
            raise ValueError(
                f"min_group_size must be >= 3 (a pose needs 3), got {self.min_group_size}"
            )
        if not 0 < self.accept_fraction <= 1 or not 0 < self.core_fraction <= 1:
            raise ValueError("accept_fraction and core_fraction must lie in (0, 1]")
        if self.min_frames < 2 or self.min_common < 2:
            raise ValueError("min_frames and min_common must be >= 2")


@dataclasses.dataclass(frozen=True)
class Segmentation:
    """What ``segment_rigid_groups`` found.

    Attributes:
        labels: (N,) int, group of each keypoint, −1 = unassigned.
        num_groups: G. Groups are ordered static first, then by size (largest first).
        R: (G, T, 3, 3), t: (G, T, 3) metres: pose of group g at frame k relative to frame 0;
            identity where ``pose_ok`` is False.
        pose_ok: (G, T) bool, the frame's RANSAC-KU fit succeeded.
        moving: (G,) bool, False for a group that the identity motion explains (background).
        points0: (N, 3) each keypoint's frame-0 position under its group's motion (NaN: −1).
        fit_fraction: (N,) share of the keypoint's frames that its group's motion fits.
    """

    labels: np.ndarray
    num_groups: int
    R: np.ndarray
    t: np.ndarray
    pose_ok: np.ndarray
    moving: np.ndarray
    points0: np.ndarray
    fit_fraction: np.ndarray


@functools.partial(jax.jit, static_argnames=("num_hypotheses",))
def _fit_frames(keys, X, Q, valid, threshold, num_hypotheses, min_inliers=3):
    """RANSAC-KU of reference X (N, 3) onto every frame Q (T, N, 3) with valid (T, N);
    a frame with fewer than ``min_inliers`` (traced) inliers is not ok."""

    def one(key, q, v):
        return ransac_kabsch(
            key, X, q, v, num_hypotheses=num_hypotheses, threshold=threshold,
            min_inliers=min_inliers,
        )  # fmt: skip

    return jax.vmap(one)(keys, Q, valid)


def _check_inputs(P, visible) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(P, np.float64)
    visible = np.asarray(visible)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"P must be (T, N, 3), got {P.shape}")
    if visible.shape != P.shape[:2]:
        raise ValueError(f"visible must be (T, N) = {P.shape[:2]} like P, got {visible.shape}")
    if visible.dtype != bool:
        raise ValueError(f"visible must be bool, got {visible.dtype}")
    T, N = visible.shape
    if T < 2:
        raise ValueError(f"segmentation needs at least 2 frames, got {T}")
    if N < 3:
        raise ValueError(f"segmentation needs at least 3 keypoints, got {N}")
    vis = visible & np.all(np.isfinite(P), axis=2) & (P[..., 2] > 0)
    return np.where(vis[..., None], P, np.nan), vis


def _back_map(R, t, P):
    """R (T, 3, 3), t (T, 3), P (T, N, 3) -> (T, N, 3): R_kᵀ (p_k − t_k)."""
    return (P - t[:, None, :]) @ R


def _forward(R, t, X):
    """X (..., N, 3) frame-0 points -> (T, N, 3): R_k X + t_k (X per frame or shared)."""
    return X @ R.transpose(0, 2, 1) + t[:, None]


def _mahalanobis_sq(r, p, sigma_rel, sigma_lat):
    """rᵀ Σ⁻¹ r for Σ = σ² p pᵀ + σ_l² I (Sherman–Morrison), r, p: (..., 3)."""
    pp = np.sum(p * p, axis=-1)
    pr = np.sum(p * r, axis=-1)
    rr = np.sum(r * r, axis=-1)
    s2 = sigma_lat**2
    return (rr - sigma_rel**2 * pr * pr / (s2 + sigma_rel**2 * pp)) / s2


class _Fitter:
    """Steps 2–3 of the module docstring on one sequence (holds P, visibility and settings)."""

    def __init__(self, P: np.ndarray, vis: np.ndarray, cfg: SegmentConfig):
        self.P, self.vis, self.cfg = P, vis, cfg
        self.T, self.N = vis.shape
        self.Pz = np.nan_to_num(P)
        self.calls = 0
        z = np.nanmedian(P[..., 2])
        # a member's residual between two noisy observations of it, with margin
        self.threshold = float(
            cfg.fit_gate * np.sqrt(2.0) * cfg.depth_sigma_rel * z + 3 * cfg.lateral_sigma_m
        )

    def poses(self, members: np.ndarray, X: np.ndarray):
        """Members (N,) bool with frame-0 points X (N, 3) -> (R, t, ok) over the frames."""
        cfg = self.cfg
        keys = jax.random.split(
            jax.random.fold_in(jax.random.PRNGKey(cfg.seed), self.calls), self.T
        )
        self.calls += 1
        valid = self.vis & members[None] & np.all(np.isfinite(X), axis=1)[None]
        res = _fit_frames(
            keys, jnp.asarray(np.nan_to_num(X), jnp.float32), jnp.asarray(self.Pz, jnp.float32),
            jnp.asarray(valid), self.threshold, num_hypotheses=cfg.num_hypotheses,
            min_inliers=max(3, min(cfg.min_pose_inliers, int(np.count_nonzero(members)))),
        )  # fmt: skip
        R = np.asarray(res.pose.R, np.float64)
        t = np.asarray(res.pose.t, np.float64)
        return R, t, np.asarray(res.ok)

    def fit_group(self, members: np.ndarray, passes: int = 1):
        """-> (R (T, 3, 3), t (T, 3), ok (T,), X (N, 3)) with frame 0 the identity; ``passes``
        RANSAC rounds against frame-0 points re-estimated from the previous round's poses
        before the final round (0: the final round on frame 0's own observations)."""
        X = np.where(self.vis[0][:, None], self.P[0], np.nan)
        if np.sum(members & np.isfinite(X[:, 0])) < 3:
            # fewer than 3 members seen in frame 0: start from the frame that sees most
            k0 = int(np.argmax(np.sum(self.vis & members[None], axis=1)))
            X = np.where(self.vis[k0][:, None], self.P[k0], np.nan)
        for _ in range(passes):
            R, t, ok = self.poses(members, X)
            Y = np.where(ok[:, None, None], _back_map(R, t, self.P), np.nan)
            X = np.nanmedian(np.where(members[None, :, None], Y, np.nan), axis=0)
        R, t, ok = self.poses(members, X)
        if not ok[0]:
            return R, t, ok & False, X
        R, t, X = refine.gauge_frame0(R, t, X, ok)  # frame 0 the identity
        return R, t, ok, X

    def score(self, R, t, ok, sigma_lat):
        """Every keypoint under one motion -> (fraction (N,), cost (N,), X (N, 3), count)."""
        cfg = self.cfg
        use = self.vis & ok[:, None]
        Y = np.where(use[..., None], _back_map(R, t, self.P), np.nan)
        with np.errstate(all="ignore"):
            X = np.nanmedian(Y, axis=0)
        r = self.Pz - _forward(R, t, np.nan_to_num(X))
        m2 = _mahalanobis_sq(r, self.Pz, cfg.depth_sigma_rel, sigma_lat)
        g2 = cfg.fit_gate**2
        count = use.sum(0)
        fits = np.sum(use & (m2 < g2), axis=0)
        cost = np.sum(np.where(use, np.minimum(m2, g2), 0.0), axis=0) / np.maximum(count, 1)
        return fits / np.maximum(count, 1), cost, X, count

    def lateral_sigma(self, R, t, ok, members, X):
        """The motion's lateral residual std on its own members (robust), floored."""
        r = self.Pz - _forward(R, t, np.nan_to_num(X))
        n = self.Pz / np.maximum(np.linalg.norm(self.Pz, axis=-1, keepdims=True), 1e-9)
        perp = r - np.sum(r * n, axis=-1, keepdims=True) * n
        use = self.vis & ok[:, None] & members[None] & np.isfinite(X[:, 0])[None]
        if use.sum() < 10:
            return self.cfg.lateral_sigma_m
        # the lower quartile: a proposal may still mix bodies (up to 3/4 of its members)
        s = np.sqrt(np.quantile(np.sum(perp * perp, axis=-1)[use], 0.25) / _CHI2_2_Q25)
        return float(max(s, self.cfg.lateral_sigma_m))


def _propose(P, vis, cfg: SegmentConfig, which: np.ndarray) -> list[np.ndarray]:
    """Step 1 on the keypoints ``which`` (N,) bool -> clusters as (N,) bool masks, and the
    clusters too small to be a group but mutually rigid (for the error of the docstring)."""
    idx = np.flatnonzero(which)
    if idx.size < 2:
        return [], []
    Pc, vc = P[:, idx], vis[:, idx]
    sig = (cfg.depth_sigma_rel, cfg.lateral_sigma_m)
    e, common = rigidity.normalised_deviations(Pc, vc, *sig)
    x = rigidity.exceedance(e, common, cfg.gate, cfg.min_common)
    bad = rigidity.clean_outliers(e, x, cfg.gate, cfg.link_threshold)
    if bad.any():
        vc = vc & ~bad
        e, common = rigidity.normalised_deviations(Pc, vc, *sig)
        x = rigidity.exceedance(e, common, cfg.gate, cfg.min_common)
    labels = rigidity.average_linkage(x, cfg.link_threshold)
    groups, small = [], []
    for c in range(labels.max() + 1):
        m = np.zeros(P.shape[1], bool)
        m[idx[labels == c]] = True
        if m.sum() >= cfg.min_group_size:
            groups.append(m)
        elif m.sum() >= 2:
            small.append(m)
    return groups, small


def _scores(fitter: _Fitter, groups, fits, count):
    """-> able (G, N) (the motion explains the keypoint), cost (G, N) (truncated cost)."""
    cfg = fitter.cfg
    scores = [fitter.score(R, t, ok, fitter.lateral_sigma(R, t, ok, m, X))
              for (R, t, ok, X), m in zip(fits, groups, strict=True)]  # fmt: skip
    frac = np.stack([s[0] for s in scores])
    able = (frac >= cfg.accept_fraction) & (count >= cfg.min_frames)[None]
    return able, np.stack([s[1] for s in scores])


def _merge(labels: np.ndarray, able: np.ndarray, fraction: float) -> bool:
    """Relabel, in place, a group whose members a larger group's motion explains (one motion
    found twice); -> whether any merged."""
    merged = False
    for a in range(able.shape[0]):
        for b in range(a + 1, able.shape[0]):
            ma, mb = labels == a, labels == b
            if not (ma.any() and mb.any()):
                continue
            # the smaller group joins when the larger one's motion explains its members
            small, big, ms = (b, a, mb) if mb.sum() <= ma.sum() else (a, b, ma)
            if able[big, ms].mean() >= fraction:
                labels[ms] = big
                merged = True
    return merged


def _found(fitter: _Fitter, free: np.ndarray, count, cfg, max_new: int = 8) -> list[np.ndarray]:
    """Sequential RANSAC on the unassigned keypoints: fit the dominant motion among them, keep
    the keypoints it explains as a new group, repeat (module docstring, step 3)."""
    free = free & (count >= max(cfg.min_frames, cfg.min_common))
    out = []
    while len(out) < max_new and free.sum() >= cfg.min_group_size:
        R, t, ok, X = fitter.fit_group(free)
        if ok.sum() < max(2, fitter.T // 2):
            break
        frac, _, _, _ = fitter.score(R, t, ok, fitter.lateral_sigma(R, t, ok, free, X))
        got = free & (frac >= cfg.accept_fraction)
        if got.sum() < cfg.min_group_size:
            break
        out.append(got)
        free = free & ~got
    return out


def segment_rigid_groups(
    P: np.ndarray, visible: np.ndarray, cfg: SegmentConfig | None = None
) -> Segmentation:
    """Segment keypoint tracks into rigid groups and find each group's poses (module docstring).

    P: (T, N, 3) float, metres, camera frame (rows not visible may hold anything);
    visible: (T, N) bool. -> Segmentation. Raises ValueError for shapes that disagree, fewer
    than 3 keypoints or 2 frames, a scene in which nothing moves, and a rigid set of keypoints
    too small to be a group.
    """
    cfg = cfg or SegmentConfig()
    P, vis = _check_inputs(P, visible)
    T, N = vis.shape
    seen = vis.sum(0)
    core = seen >= max(cfg.min_frames, cfg.core_fraction * T)
    if core.sum() < 3:
        raise ValueError(
            f"only {int(core.sum())} keypoints are seen in ≥ {cfg.core_fraction:.0%} of the "
            f"{T} frames (need ≥ 3 to propose any group)"
        )
    groups, _ = _propose(P, vis, cfg, core)
    fitter = _Fitter(P, vis, cfg)
    identity = (np.tile(np.eye(3), (T, 1, 1)), np.zeros((T, 3)), np.ones(T, bool))
    f_id, _, _, count = fitter.score(*identity, cfg.lateral_sigma_m)
    labels = np.full(N, -1)
    for _ in range(cfg.max_rounds):
        fits = [fitter.fit_group(m) for m in groups]
        able, cost = _scores(fitter, groups, fits, count)
        new = np.where(able.any(0), np.argmin(np.where(able, cost, np.inf), axis=0), -1)
        merged = _merge(new, able, cfg.merge_fraction)
        sizes = np.bincount(new[new >= 0], minlength=len(groups))
        new = np.where((new >= 0) & (sizes[np.maximum(new, 0)] >= cfg.min_group_size), new, -1)
        founded = _found(fitter, new < 0, count, cfg)
        stable = np.array_equal(new, labels) and not merged and not founded
        labels = new
        groups = [labels == g for g in range(len(groups)) if np.any(labels == g)] + founded
        if stable:
            break
    if not groups:
        raise ValueError("no rigid group of ≥ 3 keypoints could be fitted in enough frames")
    assigned = np.any(groups, axis=0)  # the groups founded in the last round count too
    leftover = ~assigned & (count >= max(cfg.min_frames, cfg.core_fraction * T))
    if leftover.sum() >= 2:
        groups = _absorb_small(fitter, groups, _propose(P, vis, cfg, leftover)[1], cfg)
    return _finish(P, vis, cfg, fitter, groups, f_id, count)


def _absorb_small(fitter: _Fitter, groups, small, cfg: SegmentConfig):
    """Clusters too small to be a group (``_propose``'s second output): each joins the group
    whose motion explains the largest share of its members' frames when that share is a
    majority (≥ 1/2: keypoints that the reassignment's ``accept_fraction`` left out, near a
    joint or noisy); one that no group explains even so moves like no group, and the scene
    has more bodies than its keypoints support (ValueError)."""
    if not small:
        return groups
    fracs = []
    for m in groups:
        R, t, ok, X = fitter.fit_group(m)
        fracs.append(fitter.score(R, t, ok, fitter.lateral_sigma(R, t, ok, m, X))[0])
    groups = list(groups)
    for m in small:
        share = np.array([f[m].mean() for f in fracs])
        best = int(np.argmax(share))
        if share[best] < 0.5:
            raise ValueError(
                f"keypoints {np.flatnonzero(m).tolist()} move rigidly together but like no group, "
                f"and {int(m.sum())} < {cfg.min_group_size} keypoints cannot support a group"
            )
        groups[best] = groups[best] | m
    return groups


def regroup(
    P: np.ndarray, visible: np.ndarray, labels: np.ndarray, cfg: SegmentConfig | None = None
) -> Segmentation:
    """The final fits of ``segment_rigid_groups`` for given labels (N,) int (−1: unassigned),
    e.g. after two groups were found to be one body. -> Segmentation (groups reordered: static
    first, then largest first)."""
    cfg = cfg or SegmentConfig()
    P, vis = _check_inputs(P, visible)
    T = vis.shape[0]
    fitter = _Fitter(P, vis, cfg)
    identity = (np.tile(np.eye(3), (T, 1, 1)), np.zeros((T, 3)), np.ones(T, bool))
    f_id, _, _, count = fitter.score(*identity, cfg.lateral_sigma_m)
    groups = [labels == g for g in np.unique(labels[labels >= 0])]
    return _finish(P, vis, cfg, fitter, groups, f_id, count)


def fit_members(
    P: np.ndarray, visible: np.ndarray, members: np.ndarray, cfg: SegmentConfig, passes: int = 1
):
    """One group's motion from its members (N,) bool, as ``segment_rigid_groups`` fits it at
    the end (RANSAC-KU, then ``refine``). -> (R (T, 3, 3), t (T, 3), ok (T,), X (N, 3), σ_l:
    the lateral noise measured on the members). ``passes``: ``_Fitter.fit_group``'s."""
    P, vis = _check_inputs(P, visible)
    return _fit_refined(_Fitter(P, vis, cfg), members, passes)


def _fit_refined(fitter: _Fitter, m: np.ndarray, passes: int = 1):
    """-> (R, t, ok, X, σ_l) of the group m: RANSAC-KU fits, refined (``refine``) when
    ``cfg.refine``; X the refined frame-0 points of the members."""
    cfg, P, vis = fitter.cfg, fitter.P, fitter.vis
    Rg, tg, okg, Xg = fitter.fit_group(m, passes)
    sigma_lat = fitter.lateral_sigma(Rg, tg, okg, m, Xg)
    if cfg.refine and okg[0]:
        use = vis & okg[:, None] & m[None] & np.isfinite(Xg[:, 0])[None]
        Rg, tg, Xr, okr = refine.refine_group(
            P[:, m], use[:, m], Rg, tg, Xg[m], cfg.depth_sigma_rel, sigma_lat
        )
        okg = okg & okr
        Xg = Xg.copy()
        Xg[m] = np.where(use[:, m].any(0)[:, None], Xr, Xg[m])
    return Rg, tg, okg, Xg, sigma_lat


def _place_unposed(fitter: _Fitter, groups, fits):
    """Groups with a pose in no frame (their members show too few inliers in frame 0, the
    frame every pose is relative to, e.g. a face of a link turned away at the start) cannot
    be placed: each one's members join the posed group whose motion explains a majority of
    their frames (as ``_absorb_small``), else they stay unassigned. -> (groups, fits) of the
    posed groups, refitted where they grew."""
    posed = [i for i, f in enumerate(fits) if f[2].any()]
    fracs = {i: fitter.score(*fits[i][:3], fits[i][4])[0] for i in posed}
    groups, grown = list(groups), set()
    for i in set(range(len(groups))) - set(posed):
        m = groups[i]
        share = {j: fracs[j][m].mean() for j in posed}
        best = max(share, key=share.get)
        if share[best] >= 0.5:
            groups[best] = groups[best] | m
            grown.add(best)
    fits = [_fit_refined(fitter, groups[j]) if j in grown else fits[j] for j in posed]
    return [groups[j] for j in posed], fits


def _finish(P, vis, cfg, fitter, groups, f_id, count) -> Segmentation:
    """Final fits, the static test, the ordering and the nothing-moves error."""
    T, N = vis.shape
    fits = [_fit_refined(fitter, m) for m in groups]
    if not all(f[2].any() for f in fits) and any(f[2].any() for f in fits):
        groups, fits = _place_unposed(fitter, groups, fits)
    moving = np.array([np.mean(f_id[m] >= cfg.accept_fraction) < 0.5 for m in groups], bool)
    if not moving.any():
        raise ValueError(
            "nothing moves: every keypoint stays where it is within the depth noise "
            f"(σ = {cfg.depth_sigma_rel:.1%} of z); there is no motion to segment"
        )
    sizes = np.array([m.sum() for m in groups])
    order = np.lexsort((-sizes, moving))  # static first, then largest first
    labels = np.full(N, -1)
    points0 = np.full((N, 3), np.nan)
    fit_fraction = np.zeros(N)
    R = np.zeros((len(order), T, 3, 3))
    t = np.zeros((len(order), T, 3))
    ok = np.zeros((len(order), T), bool)
    for g, i in enumerate(order):
        Rg, tg, okg, Xg, sigma_lat = fits[i]
        m = groups[i]
        frac, _, X, _ = fitter.score(Rg, tg, okg, sigma_lat)
        if cfg.refine and okg[0]:  # the refined (information-weighted) points of the members
            X[m] = np.where(np.isfinite(Xg[m, :1]), Xg[m], X[m])
        labels[m] = g
        points0[m] = X[m]
        fit_fraction[m] = frac[m]
        R[g], t[g], ok[g] = Rg, tg, okg
    return Segmentation(labels, len(order), R, t, ok, moving[order], points0, fit_fraction)


def adjusted_rand_index(truth: np.ndarray, pred: np.ndarray) -> float:
    """ARI from its definition (L. Hubert and P. Arabie, J. Classification 2, 1985): pair
    counts of the contingency table against their expectation under random labelling.
    Unassigned predictions (−1) count as singletons, so they cost agreement."""
    pred = pred.copy()
    free = pred < 0
    pred[free] = pred.max() + 1 + np.arange(free.sum())
    _, a = np.unique(truth, return_inverse=True)
    _, b = np.unique(pred, return_inverse=True)
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1)

    def pairs(x):
        return x * (x - 1) / 2

    index = pairs(table).sum()
    rows, cols = pairs(table.sum(1)).sum(), pairs(table.sum(0)).sum()
    expected = rows * cols / pairs(len(truth))
    return float((index - expected) / (0.5 * (rows + cols) - expected))
