"""Motion mask and moving-keypoint discovery on a synthetic static-camera sequence."""

from __future__ import annotations

import numpy as np
import pytest
from vision_synth import texture

from kpservo.vision.motion import (
    background_median,
    discover_moving_keypoints,
    motion_masks,
    motion_union,
)


def _sequence(n=20, seed=0):
    """A textured square (the body) slides and turns over a textured, static background."""
    import cv2

    rng = np.random.default_rng(seed)
    bg = texture(200, 260, seed)
    body = texture(60, 60, seed + 100)
    frames, masks, poses = [], [], []
    for k in range(n):
        cx, cy, ang = 70 + 6.0 * k, 80 + 2.0 * k, 3.0 * k
        A = cv2.getRotationMatrix2D((29.5, 29.5), ang, 1.0)
        A[:, 2] += (cx - 29.5, cy - 29.5)
        warped = cv2.warpAffine(body, A, (260, 200), flags=cv2.INTER_LINEAR)
        m = cv2.warpAffine(np.ones((60, 60), np.uint8), A, (260, 200), flags=cv2.INTER_NEAREST)
        f = np.where(m[:, :, None] > 0, warped, bg)
        f = np.clip(f.astype(int) + rng.integers(-2, 3, f.shape), 0, 255).astype(np.uint8)
        frames.append(f)
        masks.append(m.astype(bool))
        poses.append(A)
    return np.stack(frames), np.stack(masks), poses, bg


@pytest.fixture(scope="module")
def seq():
    return _sequence()


def test_background_is_recovered(seq):
    frames, masks, _, bg = seq
    est = background_median(frames)
    never = ~masks.sum(axis=0).astype(bool) | (masks.mean(axis=0) < 0.4)
    assert np.median(np.abs(est.astype(int) - bg.astype(int))[never]) <= 2


def test_motion_masks_cover_the_body(seq):
    frames, masks, _, _ = seq
    est = motion_masks(frames)
    assert est.shape == masks.shape and est.dtype == bool
    inter = (est & masks).sum(axis=(1, 2))
    union = (est | masks).sum(axis=(1, 2))
    iou = inter / union
    assert np.median(iou) >= 0.85, iou
    u = motion_union(frames)
    assert (u & masks.any(axis=0)).sum() / masks.any(axis=0).sum() >= 0.9


def test_discovery_keeps_only_moving_points(seq):
    frames, masks, poses, _ = seq
    mk = discover_moving_keypoints(frames, max_seeds=400)
    assert len(mk.uv0) >= 10
    ij = np.rint(mk.uv0[:, ::-1]).astype(int)
    assert masks[0][ij[:, 0], ij[:, 1]].all()  # every kept seed lies on the body
    assert np.all(mk.displacement_px >= 10.0)
    assert mk.kept.sum() == len(mk.uv0) and len(mk.seeds) > len(mk.uv0)
    # Most seeds are on the background, and none of those is kept.
    seeds_ij = np.rint(mk.seeds[:, ::-1]).astype(int)
    on = masks[0][seeds_ij[:, 0], seeds_ij[:, 1]]
    assert (~on).sum() > on.sum() and not np.any(mk.kept & ~on)


def test_threshold_of_displacement_matters(seq):
    frames, _, _, _ = seq
    a = discover_moving_keypoints(frames, max_seeds=300, min_displacement_px=10.0)
    b = discover_moving_keypoints(frames, max_seeds=300, min_displacement_px=1e4)
    assert len(a.uv0) > 0 and len(b.uv0) == 0


def test_static_sequence_and_bad_input():
    still = np.repeat(texture(80, 90, 3)[None], 5, axis=0)
    assert not motion_masks(still).any()
    assert len(discover_moving_keypoints(still).uv0) == 0
    with pytest.raises(ValueError, match="uint8"):
        motion_masks(np.zeros((3, 10, 10), np.float32))
