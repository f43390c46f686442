"""Rigid-group segmentation (kpservo.identify.segment) on synthetic chains with known groups."""

from __future__ import annotations

import numpy as np
import pytest

from kpservo.identify.chains import make_chain
from kpservo.identify.segment import (
    SegmentConfig,
    adjusted_rand_index,
    fit_members,
    segment_rigid_groups,
)


def test_adjusted_rand_index_reference_values():
    a = np.array([0, 0, 1, 1])
    assert adjusted_rand_index(a, np.array([5, 5, 7, 7])) == pytest.approx(1.0)
    # a worked value: truth {0,0,0,1,1,1}, prediction {0,0,1,1,2,2} -> ARI = 0.24242...
    t6, p6 = np.array([0, 0, 0, 1, 1, 1]), np.array([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(t6, p6) == pytest.approx(8 / 33, abs=1e-12)


def test_two_link_chain_groups_and_poses():
    c = make_chain(np.random.default_rng(0), num_links=2)
    s = segment_rigid_groups(c.P, c.visible)
    assert adjusted_rand_index(c.labels, s.labels) >= 0.95
    assert s.num_groups == 3
    assert not s.moving[0] and s.moving[1:].all()  # static first
    # each found group against the true group holding most of its members: the displacement
    # of those members' true frame-0 points under the found pose vs the true pose
    for g in range(s.num_groups):
        m = s.labels == g
        truth = np.bincount(c.labels[m]).argmax()
        X = np.nanmean(
            np.einsum("kba,knb->kna", c.R[truth], c.P[:, m] - c.t[truth][:, None]), axis=0
        )
        pred = np.einsum("kab,nb->kna", s.R[g], X) + s.t[g][:, None]
        true = np.einsum("kab,nb->kna", c.R[truth], X) + c.t[truth][:, None]
        err = np.linalg.norm(pred - true, axis=2)
        assert np.median(err) < 0.02, (g, np.median(err))


def test_nothing_moves_is_an_error():
    c = make_chain(np.random.default_rng(1), num_links=2, outlier_rate=0.0)
    still = np.where(c.visible[..., None], np.broadcast_to(c.P[:1], c.P.shape), np.nan)
    rng = np.random.default_rng(2)
    noisy = still * (1 + 0.02 * rng.normal(size=still.shape[:2] + (1,)))
    vis = np.ones(c.visible.shape, bool)
    with pytest.raises(ValueError, match="nothing moves"):
        segment_rigid_groups(noisy, vis)


def test_bad_shapes_are_errors():
    P = np.zeros((10, 5, 3))
    with pytest.raises(ValueError, match=r"P must be \(T, N, 3\)"):
        segment_rigid_groups(np.zeros((10, 5, 2)), np.ones((10, 5), bool))
    with pytest.raises(ValueError, match="visible must be"):
        segment_rigid_groups(P, np.ones((10, 4), bool))
    with pytest.raises(ValueError, match="visible must be bool"):
        segment_rigid_groups(P, np.ones((10, 5)))
    with pytest.raises(ValueError, match="at least 3 keypoints"):
        segment_rigid_groups(np.ones((10, 2, 3)), np.ones((10, 2), bool))
    with pytest.raises(ValueError, match="min_group_size"):
        SegmentConfig(min_group_size=2)
    with pytest.raises(ValueError, match="min_pose_inliers"):
        SegmentConfig(min_pose_inliers=2)


def test_pose_needs_min_pose_inliers():
    # one link's members hidden but for 4 in some frames: with min_pose_inliers=6 those frames
    # have no pose; with 3 they keep one (4 points at 2 % depth noise: degrees off)
    c = make_chain(np.random.default_rng(0), num_links=1, outlier_rate=0.0, dropout_rate=0.0,
                   short_track_fraction=0.0)  # fmt: skip
    link = c.labels == 1
    vis = c.visible.copy()
    hide = np.flatnonzero(link)[4:]
    few = np.arange(40, 50)
    vis[np.ix_(few, hide)] = False
    out = {}
    for k in (3, 6):
        cfg = SegmentConfig(depth_sigma_rel=0.02, min_pose_inliers=k)
        R, t, ok, X, _ = fit_members(c.P, vis, link, cfg)
        out[k] = ok
        if k == 3:
            assert ok[few].all()
    assert not out[6][few].any() and out[6][:40].all()


def test_fit_members_single_round_matches_two_rounds():
    # passes=0 (the split's fits) and passes=1 (the segmentation's) give the same motion of a
    # clean link, within the noise
    c = make_chain(np.random.default_rng(3), num_links=1, outlier_rate=0.0)
    link = c.labels == 1
    cfg = SegmentConfig(depth_sigma_rel=0.02)
    fits = [fit_members(c.P, c.visible, link, cfg, passes=p) for p in (0, 1)]
    ok = fits[0][2] & fits[1][2]
    assert ok.mean() > 0.9
    rot = [np.einsum("kab,kab->k", f[0][ok], c.R[1][ok]) for f in fits]  # trace(RᵀR_true)
    for r in rot:
        ang = np.degrees(np.arccos(np.clip((r - 1) / 2, -1, 1)))
        assert np.median(ang) < 1.0, np.median(ang)


def test_too_small_rigid_group_is_an_error():
    # a 2-link chain whose second link keeps only 2 keypoints: it moves like no group
    c = make_chain(
        np.random.default_rng(0), num_links=2, outlier_rate=0.0, short_track_fraction=0.0
    )
    keep = np.flatnonzero(c.labels != 2)
    two = np.flatnonzero(c.labels == 2)[:2]
    idx = np.concatenate([keep, two])
    with pytest.raises(ValueError, match="cannot support a group"):
        segment_rigid_groups(c.P[:, idx], c.visible[:, idx])


def test_small_leftover_cluster_joins_the_group_that_explains_it():
    # two keypoints of link 1 that jump together (5 cm, the same way) in 30 % of the frames:
    # rigid with each other, explained by link 1 in a majority of their frames but not in the
    # reassignment's 70 %; they used to raise "cannot support a group"
    c = make_chain(
        np.random.default_rng(0), num_links=2, outlier_rate=0.0, short_track_fraction=0.0
    )
    P = c.P.copy()
    two = np.flatnonzero(c.labels == 1)[:2]
    rng = np.random.default_rng(1)
    jump = rng.uniform(size=P.shape[0]) < 0.3
    jump[0] = False
    P[np.ix_(jump, two)] += np.array([0.05, -0.03, 0.02])
    seg = segment_rigid_groups(P, c.visible)
    group = np.bincount(seg.labels[c.labels == 1][2:][seg.labels[c.labels == 1][2:] >= 0])
    assert seg.labels[two[0]] == seg.labels[two[1]] == int(np.argmax(group))
    assert adjusted_rand_index(c.labels, seg.labels) > 0.9


def test_group_without_a_pose_joins_the_group_that_explains_it():
    # a link's keypoints hidden in frame 0 (a face turned away at the start) cannot be posed
    # relative to frame 0 on their own; they join the link's posed group, whose motion explains
    # them, instead of standing as a group with no pose
    from kpservo.identify.segment import _check_inputs, _fit_refined, _Fitter, _place_unposed

    c = make_chain(np.random.default_rng(0), num_links=1, outlier_rate=0.0, dropout_rate=0.0,
                   short_track_fraction=0.0)  # fmt: skip
    link = np.flatnonzero(c.labels == 1)
    late = np.zeros(c.labels.size, bool)
    late[link[::3]] = True
    vis = c.visible.copy()
    vis[:5, late] = False
    P, vis = _check_inputs(c.P, vis)
    fitter = _Fitter(P, vis, SegmentConfig(depth_sigma_rel=0.02))
    groups = [c.labels == 0, (c.labels == 1) & ~late, late]
    fits = [_fit_refined(fitter, m) for m in groups]
    assert fits[0][2].all() and fits[1][2].all() and not fits[2][2].any()
    out, out_fits = _place_unposed(fitter, groups, fits)
    assert len(out) == 2 and len(out_fits) == 2
    assert np.array_equal(out[1], c.labels == 1) and np.array_equal(out[0], c.labels == 0)
    assert out_fits[1][2].mean() > 0.9
