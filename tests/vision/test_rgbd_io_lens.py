"""RGB-D folders with a lens (camera-distortion.txt) and the refusals of files that disagree."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from kpservo.lens import Distortion
from kpservo.vision.io import read_distortion, read_rgbd_folder

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
TUM = SHARED_DATA / "tum-fr1-rpy-000-019"
K_TEXT = "100 0 15.5\n0 101 11.5\n0 0 1\n"


def make_folder(root: Path, n: int = 2, size=(24, 32), depth_size=None, K=K_TEXT) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera-intrinsics.txt").write_text(K)
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 256, (*size, 3), np.uint8)
        cv2.imwrite(str(root / f"frame-{i:06d}.color.png"), rgb)
        dh, dw = size if depth_size is None else depth_size
        depth = rng.integers(300, 3000, (dh, dw)).astype(np.uint16)
        cv2.imwrite(str(root / f"frame-{i:06d}.depth.png"), depth)
    return root


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("0.1 -0.2 0.001 0.002\n", Distortion("brown_conrady", (0.1, -0.2, 0.001, 0.002))),
        ("0.1 -0.2 0.001 0.002 0.3", Distortion("brown_conrady", (0.1, -0.2, 0.001, 0.002, 0.3))),
        (
            "# k1 k2 p1 p2 k3 k4 k5 k6\n1 2 3 4 5 6 7 8\n",
            Distortion("brown_conrady", tuple(float(x) for x in range(1, 9))),
        ),
        ("brown_conrady 0.1 0 0 0", Distortion("brown_conrady", (0.1, 0.0, 0.0, 0.0))),
        ("fisheye 0.1 -0.02 0.003 -0.0004", Distortion("fisheye", (0.1, -0.02, 0.003, -0.0004))),
        ("0 0 0 0 0", Distortion()),
    ],
)
def test_distortion_file_formats(tmp_path, text, expect):
    p = tmp_path / "camera-distortion.txt"
    p.write_text(text)
    assert read_distortion(p) == expect


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("0.1 0.2 0.3", r"brown_conrady model takes 4 or 5 or 8 coefficients .*got 3"),
        ("0.1 0.2 0.3 0.4 0.5 0.6", r"takes 4 or 5 or 8 coefficients .*got 6"),
        ("fisheye 0.1 0.2 0.3 0.4 0.5", r"fisheye model takes 4 coefficients .*got 5"),
        ("kannala 0.1 0.2 0.3 0.4", r"not a number"),
        ("0.1 0.2 0.3 0.4\n0.1 0.2 0.3 0.4", r"one row .* got 2"),
        ("", r"one row .* got 0"),
        ("0.1 nan 0 0", r"finite"),
    ],
)
def test_bad_distortion_file_is_refused_by_name(tmp_path, text, match):
    p = tmp_path / "camera-distortion.txt"
    p.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_distortion(p)
    assert str(p) in str(info.value)


def test_folder_takes_its_lens_from_the_distortion_file(tmp_path):
    root = make_folder(tmp_path / "f")
    assert read_rgbd_folder(root).intrinsics.is_pinhole
    (root / "camera-distortion.txt").write_text("-0.25 0.05 0 0 0\n")
    folder = read_rgbd_folder(root)
    assert folder.intrinsics.distortion == Distortion(coeffs=(-0.25, 0.05, 0.0, 0.0, 0.0))
    assert folder.frame(1).intrinsics == folder.intrinsics
    (root / "camera-distortion.txt").write_text("-0.25 0.05 0\n")
    with pytest.raises(ValueError, match=r"camera-distortion\.txt: .*got 3"):
        read_rgbd_folder(root)


@pytest.mark.parametrize(
    "K", ["100 0 40\n0 101 11.5\n0 0 1\n", "100 0 15.5\n0 101 -2\n0 0 1\n"], ids=["cx", "cy"]
)
def test_principal_point_outside_the_image_is_refused_by_name(tmp_path, K):
    root = make_folder(tmp_path / "f", K=K)
    with pytest.raises(ValueError, match=r"camera-intrinsics\.txt: principal point .* 32x24"):
        read_rgbd_folder(root)


def test_colour_image_of_another_size_than_the_intrinsics_is_refused_by_name(tmp_path):
    root = make_folder(tmp_path / "f")
    cv2.imwrite(str(root / "frame-000001.color.png"), np.zeros((20, 32, 3), np.uint8))
    folder = read_rgbd_folder(root)
    folder.frame(0)
    with pytest.raises(ValueError, match=r"frame-000001\.color\.png: 32x20, .*32x24"):
        folder.frame(1)


def test_depth_of_another_size_than_the_colour_is_refused_by_name(tmp_path):
    root = make_folder(tmp_path / "f", depth_size=(24, 30))
    with pytest.raises(ValueError, match=r"frame-000000\.depth\.png: depth 30x24 .* 32x24"):
        read_rgbd_folder(root).frame(0)


@pytest.fixture(scope="module")
def tum_dir() -> Path:
    if not TUM.is_dir():
        pytest.skip(f"real RGB-D frames not found at {TUM} (../shared/data is absent here)")
    return TUM


def test_tum_folder_reads_its_lens(tum_dir):
    folder = read_rgbd_folder(tum_dir)
    intr = folder.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (
        517.3, 516.5, 318.6, 255.3, 640, 480,
    )  # fmt: skip
    assert intr.distortion == Distortion(coeffs=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    f = folder.frame(0)
    assert f.intrinsics == intr and f.depth.shape == (480, 640)
    # the lens moves the corners of this image by pixels (OpenCV's undistortion as reference)
    corners = np.array([[0.0, 0.0], [639.0, 0.0], [0.0, 479.0], [639.0, 479.0]])
    ref = cv2.undistortPoints(
        corners.reshape(-1, 1, 2), intr.K, intr.distortion.opencv(), None, intr.K,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15),
    ).reshape(-1, 2)  # fmt: skip
    np.testing.assert_allclose(intr.undistort_points(corners), ref, atol=1e-3)
    assert np.min(np.linalg.norm(ref - corners, axis=1)) > 2.0
