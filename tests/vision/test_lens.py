"""The lens model (kpservo.lens) against OpenCV, and the camera paths that use it.

References: ``cv2.undistortPoints`` / ``cv2.fisheye.undistortPoints`` run to convergence (their
own termination criteria; each reference is checked by re-projecting it with
``cv2.projectPoints`` / ``cv2.fisheye.distortPoints``), and the forward models against those
two projection functions.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from kpservo.lens import Distortion, distort_normalised, undistort_normalised, undistortion_map
from kpservo.rgbd import Intrinsics, RGBDFrame
from kpservo.vision.camera import back_project, frame_points, project
from kpservo.vision.quality import reprojection_residual_px

_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15)

# Strong lenses over a 640×480 image, each invertible over the whole image.
BROWN = {
    # pure barrel k1 = −0.3: the image corner (r = 0.67) sits close to the fold (r = 0.70)
    "k1=-0.3": Intrinsics(600.0, 598.0, 318.6, 255.3, 640, 480, Distortion(coeffs=(-0.3, 0, 0, 0))),
    # TUM fr1's colour camera (the data folder's camera-distortion.txt)
    "tum-fr1": Intrinsics(
        517.3, 516.5, 318.6, 255.3, 640, 480,
        Distortion(coeffs=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    ),
    "rational": Intrinsics(
        520.0, 521.0, 322.0, 236.0, 640, 480,
        Distortion(coeffs=(-0.3, 0.1, 0.001, -0.0005, 0.0, 0.01, 0.02, 0.003)),
    ),
}  # fmt: skip
FISHEYE = {
    name: Intrinsics(300.0, 301.0, 320.0, 240.0, 640, 480, Distortion("fisheye", k))
    for name, k in [
        ("mild", (-0.01, 0.02, -0.005, 0.001)),
        ("strong", (0.3, -0.1, 0.05, -0.01)),
        ("equidistant", (0.0, 0.0, 0.0, 0.0)),
    ]
}


def image_grid(intr: Intrinsics, step: int = 4) -> np.ndarray:
    """(N, 2) raw pixels every ``step`` px over the whole image, edges included."""
    us = np.r_[np.arange(0, intr.width, step), intr.width - 1]
    vs = np.r_[np.arange(0, intr.height, step), intr.height - 1]
    uu, vv = np.meshgrid(us.astype(float), vs.astype(float))
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def _normalised(intr, uv):
    return (uv - [intr.cx, intr.cy]) / [intr.fx, intr.fy]


def opencv_undistort(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    D = intr.distortion.opencv()
    src = uv.reshape(-1, 1, 2)
    if intr.distortion.model == "fisheye":
        out = cv2.fisheye.undistortPoints(src, intr.K, D, None, intr.K, criteria=_CRIT)
    else:
        out = cv2.undistortPoints(src, intr.K, D, None, intr.K, criteria=_CRIT)
    return out.reshape(-1, 2)


def opencv_distort(intr: Intrinsics, uv_ideal: np.ndarray) -> np.ndarray:
    D = intr.distortion.opencv()
    xy = _normalised(intr, uv_ideal)
    if intr.distortion.model == "fisheye":
        return cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), intr.K, D).reshape(-1, 2)
    P = np.c_[xy, np.ones(len(xy))]
    return cv2.projectPoints(P, np.zeros(3), np.zeros(3), intr.K, D)[0].reshape(-1, 2)


@pytest.mark.parametrize("intr", [*BROWN.values(), *FISHEYE.values()], ids=[*BROWN, *FISHEYE])
def test_undistortion_matches_opencv_over_the_image(intr):
    uv = image_grid(intr)
    ref = opencv_undistort(intr, uv)
    # the reference itself has converged: it re-projects onto the raw pixels
    assert np.max(np.abs(opencv_distort(intr, ref) - uv)) < 1e-6
    ours = intr.undistort_points(uv)
    assert np.all(np.isfinite(ours)), "every pixel of these lenses has a ray"
    assert np.max(np.abs(ours - ref)) <= 1e-3
    # and the lens is strong: the raw pixels are far from the ideal ones at the edges
    assert np.max(np.abs(ours - uv)) > 5.0


@pytest.mark.parametrize("intr", [*BROWN.values(), *FISHEYE.values()], ids=[*BROWN, *FISHEYE])
def test_distortion_matches_opencv_projection(intr):
    ideal = intr.undistort_points(image_grid(intr, 16))
    np.testing.assert_allclose(intr.distort_points(ideal), opencv_distort(intr, ideal), atol=1e-6)


@pytest.mark.parametrize("intr", [*BROWN.values(), *FISHEYE.values()], ids=[*BROWN, *FISHEYE])
def test_round_trips(intr):
    uv = image_grid(intr, 2)
    assert np.max(np.abs(intr.distort_points(intr.undistort_points(uv)) - uv)) <= 1e-4
    ideal = intr.undistort_points(uv)
    assert np.max(np.abs(intr.undistort_points(intr.distort_points(ideal)) - ideal)) <= 1e-4


def test_pixels_beyond_the_fold_have_no_ray():
    # k1 = −0.3 alone: r_d = r (1 − 0.3 r²) peaks at r = 1/sqrt(0.9), r_d = 0.7027; a raw point
    # farther out has no ray on the invertible branch, and must not get a made-up one.
    d = Distortion(coeffs=(-0.3, 0, 0, 0))
    r_max = (1 / np.sqrt(0.9)) * (1 - 0.3 / 0.9)
    radii = np.array([0.1, 0.5, 0.69, 0.7, r_max + 1e-3, 0.75, 1.0])
    xy = np.stack([radii * 0.6, radii * 0.8], axis=1)
    out = undistort_normalised(xy, d)
    inside = radii < r_max
    assert np.all(np.isfinite(out[inside])) and np.all(np.isnan(out[~inside]))
    np.testing.assert_allclose(distort_normalised(out[inside], d), xy[inside], atol=1e-10)
    # non-finite input stays "no keypoint"
    assert np.all(np.isnan(undistort_normalised(np.array([[np.nan, 0.1]]), d)))


def test_no_distortion_is_the_identity_bit_for_bit():
    intr = Intrinsics(500.0, 501.0, 319.5, 239.5, 640, 480)
    assert intr.is_pinhole and intr == Intrinsics(500.0, 501.0, 319.5, 239.5, 640, 480, None)
    assert intr == dataclasses.replace(intr, distortion=Distortion(coeffs=(0.0,) * 5))
    rng = np.random.default_rng(0)
    uv = rng.uniform(-10, 650, size=(50, 2)).astype(np.float32)
    np.testing.assert_array_equal(intr.undistort_points(uv), uv.astype(np.float64))
    np.testing.assert_array_equal(intr.distort_points(uv), uv.astype(np.float64))
    z = rng.uniform(0.5, 2.0, 50)
    P, ok = back_project(uv, z, intr)
    u, v = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    expect = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
    assert ok.all()
    np.testing.assert_array_equal(P, expect.astype(np.float32))
    Q = rng.uniform([-0.5, -0.5, 0.5], [0.5, 0.5, 2.0], size=(20, 3))
    uvq = np.stack(
        [intr.fx * Q[:, 0] / Q[:, 2] + intr.cx, intr.fy * Q[:, 1] / Q[:, 2] + intr.cy], 1
    )
    np.testing.assert_array_equal(project(Q, intr), uvq)


@pytest.mark.parametrize(
    ("model", "coeffs", "match"),
    [
        ("brown_conrady", (0.1, 0.2, 0.3), "takes 4 / 5 / 8 coefficients"),
        ("brown_conrady", (0.1,) * 6, "takes 4 / 5 / 8 coefficients"),
        ("fisheye", (0.1,) * 5, "takes 4 coefficients"),
        ("kannala", (0.1,) * 4, "unknown lens model"),
        ("brown_conrady", (0.1, np.nan, 0, 0), "finite"),
    ],
)
def test_bad_distortion_is_refused(model, coeffs, match):
    with pytest.raises(ValueError, match=match):
        Distortion(model, coeffs)


def test_intrinsics_survive_asdict_and_json():
    intr = BROWN["tum-fr1"]
    assert Intrinsics(**dataclasses.asdict(intr)) == intr
    assert Intrinsics(**json.loads(json.dumps(dataclasses.asdict(intr)))) == intr
    # resizing keeps the lens: the same ray lands on the scaled pixel
    half = intr.scaled(320, 240)
    assert half.distortion == intr.distortion
    uv = image_grid(intr, 64)
    ideal_half = half.undistort_points((uv + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(ideal_half, (intr.undistort_points(uv) + 0.5) * 0.5 - 0.5, atol=1e-9)


def test_frame_points_read_depth_at_the_raw_pixel_and_use_the_undistorted_ray():
    intr = BROWN["tum-fr1"]
    # depth that differs from pixel to pixel, so reading it at the wrong pixel shows
    vv, uu = np.mgrid[0:480, 0:640].astype(np.float32)
    depth = (1.0 + 0.001 * uu + 0.0005 * vv).astype(np.float32)
    frame = RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, intr, 0.0)
    uv = np.array([[5.0, 7.0], [600.0, 30.0], [320.0, 240.0], [40.0, 470.0], [633.0, 401.0]])
    P, ok = frame_points(frame, uv, method="nearest")
    assert ok.all()
    z = depth[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    D = intr.distortion.opencv()
    ray = cv2.undistortPoints(uv.reshape(-1, 1, 2), intr.K, D, criteria=_CRIT)
    expect = np.c_[ray.reshape(-1, 2), np.ones(len(uv))] * z[:, None]
    np.testing.assert_allclose(P, expect, rtol=1e-6, atol=1e-6)
    # project() is the inverse: back to the raw pixels
    np.testing.assert_allclose(project(P.astype(np.float64), intr), uv, atol=1e-3)
    # the lens is not negligible here: the pinhole ray is centimetres off at the corners
    P_pin, _ = frame_points(dataclasses.replace(frame, intrinsics=intr.pinhole()), uv)
    assert np.max(np.linalg.norm(P_pin - P, axis=1)) > 0.01


def test_reprojection_residual_compares_raw_pixels_through_the_lens():
    intr = BROWN["k1=-0.3"]
    Q = np.array([[0.3, -0.2, 1.0], [-0.35, 0.25, 1.1], [0.0, 0.0, 1.5]])
    raw = opencv_distort(intr, np.stack([intr.fx * Q[:, 0] / Q[:, 2] + intr.cx,
                                         intr.fy * Q[:, 1] / Q[:, 2] + intr.cy], 1))  # fmt: skip
    assert np.max(reprojection_residual_px(np.eye(4), Q, raw, intr)) < 1e-6
    assert np.max(reprojection_residual_px(np.eye(4), Q, raw, intr.pinhole())) > 5.0


def test_undistortion_map_is_the_per_pixel_undistortion():
    intr = Intrinsics(80.0, 80.0, 31.5, 23.5, 64, 48, Distortion(coeffs=(-0.25, 0, 0, 0)))
    mu, mv = undistortion_map(intr)
    assert mu.shape == mv.shape == (48, 64) and mu.dtype == np.float32
    vv, uu = np.mgrid[0:48, 0:64].astype(np.float64)
    ref = opencv_undistort(intr, np.stack([uu.ravel(), vv.ravel()], 1)).reshape(48, 64, 2)
    np.testing.assert_allclose(mu, ref[..., 0], atol=1e-3)
    np.testing.assert_allclose(mv, ref[..., 1], atol=1e-3)
