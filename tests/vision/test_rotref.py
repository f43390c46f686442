"""Rotated references around a non-rotation-invariant matcher (kpservo.vision.rotref)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from vision_synth import affine, apply, texture

from kpservo.vision.matchers import make_matcher
from kpservo.vision.rotref import RotRefMatcher, ransac_inliers_2d, rotation_about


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
