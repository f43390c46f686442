"""The relative-pose app with a lens: ours and the plain baseline undistort the keypoints
(depth read at the raw pixel) before back-projection and the pixel fit, so on frames that a
distorting lens saw both recover a known motion; the pinhole control does not. Synthetic frames
(a slanted plane seen through TUM fr1's lens) with known matches, and the TUM folder where it
lies beside the checkout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.lens import Distortion
from kpservo.pipeline import relpose as rp
from kpservo.pipeline.relpose.estimator import folder_intrinsics
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.vision.camera import DepthRegistration, project
from kpservo.vision.io import read_rgbd_folder
from kpservo.vision.matchers.protocol import Matches

TUM = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum-fr1-rpy-000-019"
TUM_LENS = Distortion("brown_conrady", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
LENS = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, TUM_LENS)  # TUM fr1's colour camera
N_PLANE = np.array([0.1, -0.2, -1.0]) / np.linalg.norm([0.1, -0.2, -1.0])  # frame 0, unit
D_PLANE = -1.5  # n · X = d: the plane about 1.5 m in front of camera 0


def plane_depth(intr: Intrinsics, n: np.ndarray, d: float) -> np.ndarray:
    """(H, W) z-depth of the plane n · X = d at every raw pixel (through the lens)."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height))
    ideal = intr.undistort_points(np.stack([u.ravel(), v.ravel()], 1))
    ray = np.column_stack(
        [(ideal[:, 0] - intr.cx) / intr.fx, (ideal[:, 1] - intr.cy) / intr.fy, np.ones(len(ideal))]
    )
    z = d / (ray @ n)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return z.reshape(intr.height, intr.width).astype(np.float32)


class KnownMatches:
    """A matcher that returns given matches: detect maps an image to its frame index."""

    def __init__(self, images: list[np.ndarray], kpts: list[np.ndarray]):
        self.images, self.kpts = images, kpts

    def detect(self, image):
        return next(i for i, im in enumerate(self.images) if im is image)

    def match_features(self, a, b):
        n = len(self.kpts[a])
        idx = np.arange(n)
        return Matches(idx, idx, self.kpts[a], self.kpts[b], np.ones(n, np.float32))


def scene(T: np.ndarray):
    """Frames 0 and 1 of a plane seen through LENS, frame 1 moved by T (frame-0 points ->
    frame-1 points), and matches: integer raw pixels in frame 0 and their raw projections in
    frame 1."""
    rng = np.random.default_rng(1)
    depth0 = plane_depth(LENS, N_PLANE, D_PLANE)
    R, t = T[:3, :3], T[:3, 3]
    n1 = R @ N_PLANE
    depth1 = plane_depth(LENS, n1, D_PLANE + n1 @ t)
    uv0 = np.column_stack([rng.integers(20, 620, 400), rng.integers(20, 460, 400)]).astype(float)
    ideal = LENS.undistort_points(uv0)
    z0 = depth0[uv0[:, 1].astype(int), uv0[:, 0].astype(int)]
    X0 = np.column_stack(
        [(ideal[:, 0] - LENS.cx) / LENS.fx * z0, (ideal[:, 1] - LENS.cy) / LENS.fy * z0, z0]
    )
    uv1 = project(X0 @ R.T + t, LENS)
    keep = (z0 > 0) & np.all((uv1 > 5) & (uv1 < [635, 475]), axis=1)
    frames = [
        RGBDFrame(np.full((480, 640, 3), i, np.uint8), dep, LENS, float(i), i)
        for i, dep in enumerate([depth0, depth1])
    ]
    kpts = [uv0[keep].astype(np.float32), uv1[keep].astype(np.float32)]
    return frames, kpts


def estimator(intr: Intrinsics, frames, kpts, reprojection: bool) -> rp.Estimator:
    return rp.Estimator(
        matcher=KnownMatches([f.rgb for f in frames], kpts),
        depth_kwargs={"method": "nearest"},
        ransac=rp.RansacConf(num_hypotheses=256, threshold_m=0.01),
        intrinsics=intr,
        registration=DepthRegistration(),
        depth_intrinsics=intr,
        refine=None,
        reprojection=rp.ReprojectionConf() if reprojection else None,
    )


@pytest.mark.parametrize("reprojection", [True, False], ids=["ours", "baseline-fit"])
def test_lens_model_recovers_a_known_motion_that_the_pinhole_misses(reprojection):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians([4.0, -6.0, 2.0])).as_matrix()
    T[:3, 3] = [0.06, -0.03, 0.04]
    frames, kpts = scene(T)
    assert len(kpts[0]) > 200
    errs = {}
    for lens in (True, False):
        intr = LENS if lens else LENS.pinhole()
        res = estimator(intr, frames, kpts, reprojection).run(frames)
        assert res[1]["ok"]
        errs[lens] = rp.pose_errors(res[1]["T"], T)
    rot, trans = errs[True]
    assert rot < 0.1 and trans < 0.003, errs  # nearest-pixel depth is the only error left
    assert errs[False][0] > 3 * rot and errs[False][1] > 3 * trans, errs


def test_fit_pixels_are_the_undistorted_keypoints():
    frames, kpts = scene(np.eye(4))
    est = estimator(LENS, frames, kpts, True)
    uv, ok = est.fit_pixels(kpts[1])
    assert ok.all()
    np.testing.assert_allclose(uv, LENS.undistort_points(kpts[1]), atol=1e-9)
    pin = dataclasses.replace(est, intrinsics=LENS.pinhole())
    uv_pin, _ = pin.fit_pixels(kpts[1])
    np.testing.assert_array_equal(uv_pin, np.asarray(kpts[1], np.float64))


@pytest.mark.skipif(not TUM.is_dir(), reason=f"TUM fr1/rpy window not found at {TUM}")
def test_tum_window_gives_ours_and_the_baseline_the_same_lens():
    folder = read_rgbd_folder(TUM, first=0, last=1, require_poses=True)
    assert not folder.intrinsics.is_pinhole
    frames = [folder.frame(k) for k in range(len(folder))]
    cfg = rp.RelativePoseConf(data_dir=str(TUM))
    cfg.registration = dataclasses.replace(cfg.registration, mode="none")
    ours, _ = rp.make_estimator(cfg, folder, frames)
    base = rp.baseline_estimator(folder, cfg.lens)
    assert ours.intrinsics.distortion == base.intrinsics.distortion == folder.intrinsics.distortion
    assert folder_intrinsics(folder, lens=False).is_pinhole
    cfg.lens = False
    ours_pin, _ = rp.make_estimator(cfg, folder, frames)
    assert (
        ours_pin.intrinsics.is_pinhole
        and rp.baseline_estimator(folder, False).intrinsics.is_pinhole
    )
