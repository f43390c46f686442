"""Reading RGB-D folders (kpservo.vision.io)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from kpservo.vision.io import read_depth, read_rgbd_folder


def _write_folder(root, n=3, with_poses=True):
    K = np.array([[500.0, 0, 31.5], [0, 510.0, 23.5], [0, 0, 1]])
    np.savetxt(root / "camera-intrinsics.txt", K)
    rng = np.random.default_rng(0)
    for i in range(n):
        stem = root / f"frame-{10 + i:06d}"
        rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        cv2.imwrite(str(stem) + ".color.png", rgb[:, :, ::-1])
        depth = np.full((48, 64), 1000 + 100 * i, np.uint16)
        depth[0, 0] = 0
        cv2.imwrite(str(stem) + ".depth.png", depth)
        if with_poses:
            T = np.eye(4)
            T[0, 3] = 0.1 * i
            np.savetxt(str(stem) + ".pose.txt", T)
    return K


def test_reads_frames_intrinsics_and_relative_poses(tmp_path):
    _write_folder(tmp_path)
    f = read_rgbd_folder(tmp_path)
    assert f.ids == (10, 11, 12) and len(f) == 3
    assert f.intrinsics.fx == 500.0 and f.intrinsics.width == 64 and f.intrinsics.height == 48
    fr = f.frame(2)
    assert fr.rgb.shape == (48, 64, 3) and fr.depth.dtype == np.float32
    assert fr.depth[1, 1] == pytest.approx(1.2) and fr.depth[0, 0] == 0.0
    # Camera-to-world translations along x: camera 2 sees camera-0 points 0.2 m to the -x.
    T = f.relative_pose(2, 0)
    np.testing.assert_allclose(T[:3, 3], [-0.2, 0, 0], atol=1e-12)
    sub = read_rgbd_folder(tmp_path, first=11, stride=2)
    assert sub.ids == (11,)
    cm = read_rgbd_folder(tmp_path, depth_scale=0.01)
    assert cm.frame(0).depth[1, 1] == pytest.approx(10.0)


def test_missing_things_fail_loudly(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        read_rgbd_folder(tmp_path / "nope")
    with pytest.raises(ValueError, match="no frames"):
        read_rgbd_folder(tmp_path)
    _write_folder(tmp_path, with_poses=False)
    assert read_rgbd_folder(tmp_path).poses_c2w is None
    with pytest.raises(FileNotFoundError, match="pose"):
        read_rgbd_folder(tmp_path, require_poses=True)
    with pytest.raises(ValueError, match="depth_scale"):
        read_depth(tmp_path / "frame-000010.depth.png", depth_scale=0)
    (tmp_path / "camera-intrinsics.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="camera-intrinsics"):
        read_rgbd_folder(tmp_path)


def test_redkitchen_layout(redkitchen_dir):
    f = read_rgbd_folder(redkitchen_dir, last=302)
    assert f.ids == (300, 301, 302)
    fr = f.frame(0)
    assert fr.rgb.shape == (480, 640, 3) and fr.intrinsics.fx == 585.0
    valid = fr.depth > 0
    assert 0.5 < np.median(fr.depth[valid]) < 4.0  # metres, not millimetres
    np.testing.assert_allclose(f.relative_pose(0, 0), np.eye(4), atol=1e-12)
