"""RANSAC inliers and the tracking quality score n_in / (1 + r_in) (kpservo.vision.quality)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.geometry import Pose
from kpservo.rgbd import Intrinsics
from kpservo.vision.camera import project
from kpservo.vision.quality import (
    frame_quality,
    reprojection_residual_px,
    tracking_quality,
)

INTR = Intrinsics(500.0, 500.0, 320.0, 200.0, 640, 400)


def _scene(n=50, seed=0):
    rng = np.random.default_rng(seed)
    P = np.column_stack(
        [rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.8, 1.5, n)]
    )
    R = Rotation.from_rotvec([0.05, -0.1, 0.2]).as_matrix()
    t = np.array([0.02, -0.01, 0.05])
    return P, R, t


def test_residual_is_zero_for_exact_correspondences_and_measures_pixels():
    P, R, t = _scene()
    uv = project(P @ R.T + t, INTR)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    np.testing.assert_allclose(reprojection_residual_px(T, P, uv, INTR), 0.0, atol=1e-9)
    shifted = uv + np.array([3.0, 4.0])
    np.testing.assert_allclose(reprojection_residual_px(T, P, shifted, INTR), 5.0, atol=1e-9)
    # The same through a (JAX) Pose.
    r = reprojection_residual_px(Pose(R, t), P, shifted, INTR)
    np.testing.assert_allclose(r, 5.0, atol=1e-5)
    behind = reprojection_residual_px(np.diag([1.0, 1.0, -1.0, 1.0]), P, uv, INTR)
    assert np.all(np.isinf(behind))


def test_frame_quality_and_score():
    P, R, t = _scene()
    uv = project(P @ R.T + t, INTR) + 2.0 * np.array([0.6, 0.8])  # 2 px everywhere
    inl = np.zeros(len(P), bool)
    inl[:30] = True
    q = frame_quality(Pose(R, t), inl, P, uv, INTR)
    assert q.num_inliers == 30
    assert q.residual_px == pytest.approx(2.0, abs=1e-4)
    assert q.score == pytest.approx(30 / 3.0, rel=1e-4)
    none = frame_quality(Pose(R, t), np.zeros(len(P), bool), P, uv, INTR)
    assert none.num_inliers == 0 and none.score == 0.0


def test_tracking_quality_matches_the_paper_formula():
    n = np.array([300.0, 320.0, 310.0])
    r = np.array([2.0, 2.2, 2.4])
    assert tracking_quality(n, r) == pytest.approx(310.0 / 3.2)
    # Frames without inliers count in n̄ (as 0) but not in r̄.
    assert tracking_quality(np.array([100.0, 0.0]), np.array([1.0, np.nan])) == pytest.approx(
        50.0 / 2.0
    )
    assert tracking_quality(np.zeros(2), np.full(2, np.nan)) == 0.0
    with pytest.raises(ValueError):
        tracking_quality(np.ones(3), np.ones(2))
