"""Rotated references around a non-rotation-invariant matcher (kpservo.vision.rotref)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from vision_synth import affine, apply, texture

from kpservo.vision.matchers import Features, make_matcher
from kpservo.vision.rotref import (
    RotRefMatcher,
    ransac_inliers_2d,
    ransac_iterations,
    rotation_about,
)


def _disc_scene(size=256, radius=110, seed=7):
    """A textured disc on a flat background: rotating it about the centre changes nothing
    but the disc's orientation, so the ground truth is the rotation itself."""
    tex = texture(size, size, seed)
    mask = np.zeros((size, size), np.uint8)
    c = (size - 1) / 2.0
    cv2.circle(mask, (int(c), int(c)), radius, 1, -1)
    img = np.where(mask[:, :, None] > 0, tex, 60).astype(np.uint8)
    return img, mask.astype(bool), (c, c)


def _rotated(img, center, angle):
    A = affine(angle, center)
    h, w = img.shape[:2]
    return cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_CUBIC, borderValue=(60, 60, 60)), A


@pytest.fixture(scope="module")
def scene():
    return _disc_scene()


@pytest.fixture(scope="module")
def xfeat():
    return make_matcher("xfeat", top_k=512)


@pytest.mark.parametrize("angle", [90.0, 180.0])
def test_rotref_recovers_large_rotations(scene, xfeat, angle):
    img, mask, c = scene
    cur, A = _rotated(img, c, angle)
    plain = xfeat.match(img, cur, mask, mask)
    # Inliers of a similarity (4 DoF): hundreds of wrong mutual-NN matches still let an 8-DoF
    # homography collect a dozen chance inliers, which would flatter the plain matcher.
    plain_inl = ransac_inliers_2d(
        plain.kpts0, plain.kpts1, model="similarity", threshold_px=3.0
    ).sum()
    rr = RotRefMatcher(xfeat, num_refs=12, ransac_model="similarity")
    ref = rr.set_reference(img, mask)
    res = rr.match(cur, mask)
    assert res.num_inliers >= 3 * max(plain_inl, 1), (res.num_inliers, plain_inl)
    assert res.num_inliers >= 30
    assert abs(((res.angle_deg - angle) + 180) % 360 - 180) <= 30
    # Identities are I_0's: the inlier kpts0 are I_0 keypoints and map onto kpts1 by the
    # true rotation, up to the snap distance (≤ 3 px) and XFeat's pixel grid.
    inl = res.inliers
    np.testing.assert_array_equal(res.matches.kpts0, ref.kpts[res.matches.idx0])
    err = np.linalg.norm(apply(A, res.matches.kpts0[inl]) - res.matches.kpts1[inl], axis=1)
    assert np.median(err) <= 3.0 and np.mean(err < 4.5) > 0.9
    assert res.inliers_per_ref.shape == (12,) and res.inliers_per_ref.max() == res.num_inliers


def test_references_are_snapped_to_unique_reference_keypoints(scene, xfeat):
    img, mask, _ = scene
    rr = RotRefMatcher(xfeat, num_refs=6, snap_px=3.0)
    ref = rr.set_reference(img, mask)
    assert len(rr.references) == 6 and [r.angle_deg for r in rr.references] == [
        0,
        60,
        120,
        180,
        240,
        300,
    ]
    for r in rr.references[1:]:
        assert len(r.ref_index) == len(r.features) > 10
        assert len(np.unique(r.ref_index)) == len(r.ref_index)
        back = apply(cv2.invertAffineTransform(r.A), r.features.kpts)
        assert np.all(np.linalg.norm(back - ref.kpts[r.ref_index], axis=1) <= 3.0 + 1e-4)


def test_rotref_on_a_rotation_invariant_matcher_still_works(scene):
    img, mask, c = scene
    cur, _ = _rotated(img, c, 135.0)
    rr = RotRefMatcher(make_matcher("sift"), num_refs=4)
    rr.set_reference(img, mask)
    assert rr.match(cur, mask).num_inliers >= 30


def test_textureless_frame_and_errors(scene, xfeat):
    img, mask, _ = scene
    rr = RotRefMatcher(xfeat, num_refs=3)
    with pytest.raises(RuntimeError, match="before set_reference"):
        rr.match(img)
    rr.set_reference(img, mask)
    res = rr.match(np.full_like(img, 60))
    assert len(res.matches) == 0 and res.num_inliers == 0
    with pytest.raises(ValueError):
        RotRefMatcher(xfeat, num_refs=0)
    with pytest.raises(ValueError):
        RotRefMatcher(xfeat, ransac_model="affine3d")


def test_rotation_about_keeps_the_centre_fixed():
    A = rotation_about((30.0, 40.0), 90.0)
    np.testing.assert_allclose(apply(A, [[30.0, 40.0]]), [[30.0, 40.0]], atol=1e-9)
    # +90° on screen (y down): a point to the right of the centre goes up.
    np.testing.assert_allclose(apply(A, [[40.0, 40.0]]), [[30.0, 30.0]], atol=1e-9)


def test_ransac_2d_needs_enough_points():
    p = np.random.default_rng(0).random((3, 2)) * 100
    for model in ("homography", "similarity", "fundamental"):
        inl = ransac_inliers_2d(p[:1], p[:1], model=model)
        assert inl.shape == (1,) and not inl.any()


# ---- the pruned search (count matches of every reference, verify only what can still win) ----


def _same_choice(a, b) -> bool:
    return (
        a.best == b.best
        and np.array_equal(a.inliers, b.inliers)
        and np.array_equal(a.matches.idx0, b.matches.idx0)
        and np.array_equal(a.matches.kpts1, b.matches.kpts1)
    )


def _pair(matcher, img, mask, **kw):
    pruned = RotRefMatcher(matcher, **kw)
    exhaustive = RotRefMatcher(matcher, search="exhaustive", **kw)
    pruned.set_reference(img, mask)
    exhaustive.set_reference(img, mask)
    return pruned, exhaustive


@pytest.mark.parametrize(
    "model, step_deg",
    # every 29° over a full turn (references 30° apart, so rotations fall on, beside and
    # between them); the similarity's exhaustive RANSACs are slow, so fewer there
    [("homography", 29.0), ("similarity", 67.0)],
)
def test_pruned_search_picks_the_exhaustive_reference_on_synthetic_rotations(
    scene, xfeat, model, step_deg
):
    img, mask, c = scene
    pruned, exhaustive = _pair(xfeat, img, mask, num_refs=12, ransac_model=model)
    verified = []
    for angle in np.arange(0.0, 360.0, step_deg):
        cur, _ = _rotated(img, c, float(angle))
        frame = xfeat.detect(cur, mask)
        a, b = exhaustive.match_features(frame), pruned.match_features(frame)
        assert _same_choice(a, b), (angle, a.inliers_per_ref, b.inliers_per_ref)
        # the chosen reference's count is the exhaustive one's; the others are never above it
        assert b.inliers_per_ref[b.best] == a.inliers_per_ref[a.best] == b.num_inliers
        assert np.all(b.inliers_per_ref <= b.num_inliers)
        # the batched counts are every reference's mutual-NN match counts (here: no ties)
        exact = [len(xfeat.match_features(r.features, frame)) for r in pruned.references]
        np.testing.assert_array_equal(b.match_counts, exact)
        np.testing.assert_array_equal(a.match_counts, exact)
        verified.append(int((b.inliers_per_ref >= 0).sum()))
    assert np.mean(verified) < 6, verified  # the point of it: most references never verified


def test_pruned_search_without_batched_counts_matches_exhaustive(scene):
    # SIFT has no match_counts: every reference is matched and counted exactly, only the
    # RANSACs are pruned.
    img, mask, c = scene
    sift = make_matcher("sift")
    pruned, exhaustive = _pair(sift, img, mask, num_refs=4)
    assert pruned._stack is None
    for angle in (0.0, 70.0, 135.0, 250.0):
        cur, _ = _rotated(img, c, angle)
        frame = sift.detect(cur, mask)
        assert _same_choice(exhaustive.match_features(frame), pruned.match_features(frame))


def test_pruned_search_on_empty_and_textureless_frames(scene, xfeat):
    img, mask, _ = scene
    pruned, exhaustive = _pair(xfeat, img, mask, num_refs=3)
    empty = xfeat.detect(np.full_like(img, 60))
    for rr in (pruned, exhaustive):
        res = rr.match_features(empty)
        assert res.best == 0 and len(res.matches) == 0 and res.num_inliers == 0
        assert res.inliers.shape == (0,) and res.inliers_per_ref.shape == (3,)
    np.testing.assert_array_equal(pruned.score_references(empty)[0], np.zeros(3, np.int64))


def test_match_counts_bound_mutual_nn_on_random_descriptors(xfeat):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(3)

    def feats(n, dup_from=None):
        d = rng.normal(size=(n, 64)).astype(np.float32)
        if dup_from is not None:  # near copies: mutual pairs above the cosine threshold
            d[: len(dup_from)] = dup_from + 0.05 * rng.normal(size=dup_from.shape)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return Features(rng.random((n, 2)).astype(np.float32) * 100, d,
                        np.ones(n, np.float32), (100, 100))  # fmt: skip

    frame = feats(300)
    refs = [feats(120, frame.desc[:40]), feats(0), feats(7), feats(200, frame.desc[100:190])]
    stack = xfeat.prepare_stack(refs)
    sm = xfeat.match_stack(stack, frame)
    exact = [xfeat.match_features(r, frame) for r in refs]
    np.testing.assert_array_equal(sm.counts, [len(m) for m in exact])
    np.testing.assert_array_equal(xfeat.match_counts(stack, frame), sm.counts)
    assert sm.counts[0] >= 30 and sm.counts[3] >= 70 and sm.counts[1] == 0 and not sm.tied.any()
    for j, (r, m) in enumerate(zip(refs, exact, strict=True)):  # the very matches, not only counts
        got = sm.matches(j, r, frame)
        for name in ("idx0", "idx1", "kpts0", "kpts1", "scores"):
            np.testing.assert_array_equal(getattr(got, name), getattr(m, name), err_msg=name)
    # exact ties (a duplicated reference descriptor): the count can only rise, and the tied
    # set's pairs are refused (the matcher decides them)
    tied = Features(refs[0].kpts[[0, 0]], refs[0].desc[[0, 0]], np.ones(2, np.float32), (100, 100))
    st = xfeat.match_stack(xfeat.prepare_stack([tied]), frame)
    assert st.tied[0] and st.counts[0] >= len(xfeat.match_features(tied, frame))
    assert st.matches(0, tied, frame) is None
    assert xfeat.match_counts(stack, feats(0)).tolist() == [0, 0, 0, 0]
    # the device branch (torch reductions, as on CUDA) gives the host branch's candidates
    from kpservo.vision.matchers.xfeat import mnn_candidates_numpy, mnn_candidates_torch

    sim = stack.desc @ torch.from_numpy(frame.desc).T
    host = mnn_candidates_numpy(sim.numpy(), stack, xfeat.min_cossim)
    dev = mnn_candidates_torch(sim, stack, xfeat.min_cossim)
    for a, b in zip(host, dev, strict=True):
        np.testing.assert_array_equal(a, b)


def test_match_counts_refuse_mismatched_descriptors(xfeat):
    d = np.eye(64, dtype=np.float32)[:5]
    f64 = Features(np.zeros((5, 2), np.float32), d, np.ones(5, np.float32), (10, 10))
    f32 = Features(np.zeros((5, 2), np.float32), d[:, :32].copy(), np.ones(5, np.float32), (10, 10))
    with pytest.raises(ValueError, match="32-D"):
        xfeat.match_counts(xfeat.prepare_stack([f64]), f32)
    with pytest.raises(ValueError, match="descriptor sizes differ"):
        xfeat.prepare_stack([f64, f32])


def test_ransac_iterations_is_opencvs_formula():
    # N = log(1 − p) / log(1 − w^s), rounded, at most max_iters
    assert ransac_iterations(0.999, 0.5, 4, 2000) == round(math.log(0.001) / math.log(1 - 0.5**4))
    assert ransac_iterations(0.999, 0.05, 4, 2000) == 2000
    assert ransac_iterations(0.999, 0.0, 4, 2000) == 2000
    assert ransac_iterations(0.999, 1.0, 4, 2000) == 1
    assert ransac_iterations(0.99999, 0.7, 2, 50) <= 50
    # more confidence, or a lower ratio, never costs fewer iterations
    for w in (0.2, 0.4, 0.6, 0.9):
        assert ransac_iterations(0.99999, w, 4, 10**6) >= ransac_iterations(0.999, w, 4, 10**6)
        assert ransac_iterations(0.999, w, 4, 10**6) >= ransac_iterations(0.999, w + 0.05, 4, 10**6)


def test_pruned_search_refuses_bad_settings_and_input(scene, xfeat):
    img, mask, _ = scene
    with pytest.raises(ValueError, match="unknown search"):
        RotRefMatcher(xfeat, search="greedy")
    with pytest.raises(ValueError, match="bound_confidence"):
        RotRefMatcher(xfeat, bound_confidence=1.0)
    with pytest.raises(ValueError, match="rerun_fraction"):
        RotRefMatcher(xfeat, rerun_fraction=1.5)
    with pytest.raises(ValueError, match="max_iters"):
        RotRefMatcher(xfeat, max_iters=0)
    rr = RotRefMatcher(xfeat, num_refs=3)
    with pytest.raises(RuntimeError, match="before set_reference"):
        rr.score_references(xfeat.detect(img))
    rr.set_reference(img, mask)
    with pytest.raises(TypeError, match="Features"):
        rr.match_features(img)
    with pytest.raises(ValueError, match="confidence"):
        ransac_iterations(1.0, 0.5, 4, 100)
    with pytest.raises(ValueError, match=">= 1"):
        ransac_iterations(0.99, 0.5, 0, 100)
    with pytest.raises(ValueError, match="same length"):
        ransac_inliers_2d(np.zeros((5, 2)), np.zeros((4, 2)))


@pytest.fixture(scope="module")
def twin_turn():
    """A turn in place of the RVR+ twin (every 3rd frame of the paper's T = 36 sequence,
    ~31° apart) and its dilated motion masks, as the Table II analysis sees them."""
    pytest.importorskip("mujoco")
    from kpservo.pipeline.identification import record_excitation
    from kpservo.pipeline.rvr import ExcitationConfig
    from kpservo.pipeline.rvr.analysis import _dilated_masks
    from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

    cfg = RVRTwinConfig(seed=1)
    with RVRTwin(cfg) as twin:
        twin.reset(pose_2d=np.array([0.03, -0.02, 0.7]))
        frames = record_excitation(twin, twin, ExcitationConfig("rotation").commands(), cfg.dt_s)
    images = np.asarray([f.rgb for f in frames])
    masks = _dilated_masks(images, 8)
    return images[::3], masks[::3]


def test_pruned_search_picks_the_exhaustive_reference_on_twin_frames(twin_turn):
    from kpservo.pipeline.rvr.tracking import Reidentifier

    images, masks = twin_turn
    reid = Reidentifier("xfeat+rotref", images[0], masks[0], matcher_kwargs={"top_k": 1024})
    rr = reid.rotref
    assert rr.search == "pruned" and rr._stack is not None  # the analysis's default path
    best = []
    for img, mask in zip(images[1:], masks[1:], strict=True):
        frame = rr.matcher.detect(img, mask)
        b = rr.match_features(frame)
        rr.search = "exhaustive"
        a = rr.match_features(frame)
        rr.search = "pruned"
        assert _same_choice(a, b), (a.inliers_per_ref, b.inliers_per_ref)
        assert b.num_inliers >= 20
        best.append(b.best)
    assert len(set(best)) >= 6  # the turn visits most references
