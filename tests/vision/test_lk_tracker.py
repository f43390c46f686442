"""Lucas–Kanade tracker on synthetic sequences with known motion (kpservo.vision.trackers)."""

from __future__ import annotations

import numpy as np
import pytest
from vision_synth import affine, apply, texture, warp

from kpservo.vision.trackers import LKTracker, Tracker, make_tracker, seed_points


def _sequence(tex, n=30, deg_per_frame=1.5, shift_per_frame=(0.7, -0.4)):
    h, w = tex.shape[:2]
    As = [
        affine(
            k * deg_per_frame,
            (w / 2, h / 2),
            shift=(k * shift_per_frame[0], k * shift_per_frame[1]),
        )
        for k in range(n)
    ]
    return [warp(tex, A) for A in As], As


@pytest.fixture(scope="module")
def seq():
    tex = texture(seed=5)
    frames, As = _sequence(tex)
    h, w = tex.shape[:2]
    mask = np.zeros((h, w), bool)
    mask[40:-40, 50:-50] = True  # stay inside the frame over the whole motion
    uv0 = seed_points(frames[0], 150, mask=mask)
    return frames, As, uv0


# Plain frame-to-frame LK drifts (≈ 2 px here after 30 frames of 1.5° each); refined does not.
@pytest.mark.parametrize("refine,tol", [(True, 0.1), (False, 3.0)])
def test_lk_follows_rotation_and_translation(seq, refine, tol):
    frames, As, uv0 = seq
    assert len(uv0) >= 100
    tr = LKTracker(refine=refine).track(frames, uv0)
    assert tr.uv.shape == (len(frames), len(uv0), 2) and tr.visible.shape == (len(frames), len(uv0))
    gt = np.stack([apply(A, uv0) for A in As])
    err = np.linalg.norm(tr.uv - gt, axis=2)
    v = tr.visible[-1]
    assert v.mean() >= 0.9
    assert np.median(err[-1][v]) <= tol, np.median(err[-1][v])
    np.testing.assert_array_equal(tr.uv[0], uv0)


def test_refinement_removes_drift(seq):
    frames, As, uv0 = seq
    gt = np.stack([apply(A, uv0) for A in As])
    errs = {}
    for refine in (True, False):
        tr = LKTracker(refine=refine).track(frames, uv0)
        errs[refine] = np.median(np.linalg.norm(tr.uv[-1] - gt[-1], axis=1)[tr.visible[-1]])
    assert errs[True] < 0.5 * errs[False]


def test_points_that_leave_or_are_occluded_are_lost_and_stay_put():
    tex = texture(seed=6)
    h, w = tex.shape[:2]
    frames = [warp(tex, affine(0.0, (0, 0), shift=(3.0 * k, 0.0))) for k in range(12)]
    uv0 = np.array([[w - 12.0, 100.0], [40.0, 200.0], [150.0, 60.0]], np.float32)
    occluded = [f.copy() for f in frames]
    for f in occluded[6:]:
        f[40:80, 130:190] = 0  # a flat patch covers the third point from frame 6 on
    tr = LKTracker().track(occluded, uv0)
    assert not tr.visible[-1, 0]  # left the image
    assert tr.visible[-1, 1]
    assert not tr.visible[-1, 2]
    k = int(np.argmin(tr.visible[:, 2]))
    np.testing.assert_array_equal(tr.uv[k:, 2], np.repeat(tr.uv[k - 1 : k, 2], 12 - k, axis=0))
    assert np.all(np.isfinite(tr.uv))
    # Lost is final: visibility never comes back.
    assert np.all(np.diff(tr.visible.astype(int), axis=0) <= 0)


def test_protocol_and_errors(tex):
    t = make_tracker("lk")
    assert isinstance(t, Tracker)
    with pytest.raises(RuntimeError, match="before reset"):
        LKTracker().step(tex)
    with pytest.raises(ValueError, match="points"):
        t.reset(tex, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        t.reset(tex, np.array([[np.nan, 1.0]]))
    t.reset(tex, np.zeros((0, 2)))
    uv, vis = t.step(tex)
    assert uv.shape == (0, 2) and vis.shape == (0,)
    with pytest.raises(ValueError, match="unknown tracker"):
        make_tracker("klt")


def test_seed_points_on_flat_image_is_empty():
    assert seed_points(np.full((50, 60, 3), 7, np.uint8)).shape == (0, 2)


def test_anchored_predictor_subset_keeps_the_tracks(seq):
    """AnchoredLKTracker(predict_points=m): the frame-to-frame pass on m of the points only,
    the homography predicting the rest. The anchoring pass still measures every point, so the
    tracks stay on the truth as closely as with the full pass (within 0.05 px median) and
    about as many survive; with m ≥ the point count it is the full pass, bit for bit."""
    frames, As, uv0 = seq
    gt = np.stack([apply(A, uv0) for A in As])
    full = make_tracker("lk_anchored").track(frames, uv0)
    same = make_tracker("lk_anchored", predict_points=len(uv0)).track(frames, uv0)
    np.testing.assert_array_equal(same.uv, full.uv)
    np.testing.assert_array_equal(same.visible, full.visible)
    sub = make_tracker("lk_anchored", predict_points=32).track(frames, uv0)
    for tr in (full, sub):
        assert tr.visible[-1].mean() >= 0.9
    e_full = np.median(np.linalg.norm(full.uv - gt, axis=2)[full.visible])
    e_sub = np.median(np.linalg.norm(sub.uv - gt, axis=2)[sub.visible])
    assert e_sub <= e_full + 0.05, (e_sub, e_full)
    with pytest.raises(ValueError, match="predict_points"):
        make_tracker("lk_anchored", predict_points=3)
