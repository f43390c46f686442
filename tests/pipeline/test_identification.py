"""Identification stage on the rendered T-shape: dims, M against eq. (1), persistence."""

from __future__ import annotations

import dataclasses
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry import so3
from kpservo.pipeline.estimate import PoseEstimatorConfig
from kpservo.pipeline.identification import Identification, IdentificationConfig
from kpservo.sim.tshape import TShapeWorld


def test_discovers_planar_space(tshape_identification):
    _, ident, _, _ = tshape_identification
    assert ident.dims == (2, 1)
    assert ident.fit["ok"]
    assert ident.uv0.shape[0] >= 100  # dense seeds on the body
    assert ident.pose_ok.mean() > 0.95


def test_poses_match_ground_truth(tshape_identification):
    """Per-frame RANSAC-KU poses against the simulator's true relative poses."""
    cfg, ident, frames, T_ref = tshape_identification
    with TShapeWorld(cfg) as world:
        world.reset(qpos=np.zeros(3))
        q = np.zeros(3)
        errs_r, errs_c = [], []
        centroid = ident.P0[ident.valid0].mean(axis=0)
        for k in range(len(frames)):
            if k:
                q = q + ident.commands[k - 1] * cfg.dt_s
            world.set_joint_positions(q)
            D = world.relative_pose(world.body_pose_cam(), T_ref)
            R, t = np.asarray(D.R), np.asarray(D.t)
            Re, te = ident.rotations[k], ident.translations[k]
            errs_r.append(np.degrees(float(so3.angle(jnp.asarray(R.T @ Re, jnp.float32)))))
            # error of the body's centroid (a material point), not of the camera origin
            errs_c.append(np.linalg.norm((R @ centroid + t) - (Re @ centroid + te)))
    assert np.median(errs_r) < 1.0, np.median(errs_r)
    assert np.median(errs_c) < 3e-3, np.median(errs_c)


def test_input_map_matches_truth(tshape_identification):
    """The fitted M predicts the measured q̇ better than 10 % of its own scale."""
    _, ident, _, _ = tshape_identification
    qd = np.asarray(ident.space.trim(jnp.asarray(ident.q)))
    ok = ident.pose_ok[:-1] & ident.pose_ok[1:]
    qdot = np.diff(qd, axis=0)[ok] / ident.dt
    pred = ident.commands[ok] @ ident.M.T
    rel = np.linalg.norm(qdot - pred) / np.linalg.norm(qdot)
    assert rel < 0.1, rel
    # decoupling: the rotation coordinate is driven by the hinge command only
    assert abs(ident.M[2, 2]) > 10 * max(abs(ident.M[2, 0]), abs(ident.M[2, 1]))


def test_save_load_roundtrip(tshape_identification, tmp_path):
    _, ident, _, _ = tshape_identification
    path = ident.save(tmp_path / "ident.npz")
    back = Identification.load(path)
    assert back.dims == ident.dims
    np.testing.assert_array_equal(back.M, ident.M)
    np.testing.assert_array_equal(back.reference.rgb, ident.reference.rgb)
    np.testing.assert_array_equal(np.asarray(back.space.axes_t), np.asarray(ident.space.axes_t))
    assert back.space.translation_origin == ident.space.translation_origin


def test_load_refuses_bad_files(tshape_identification, tmp_path):
    _, ident, _, _ = tshape_identification
    path = ident.save(tmp_path / "ident.npz")
    raw = path.read_bytes()

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated.npz"):
        Identification.load(truncated)

    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="garbage.npz"):
        Identification.load(garbage)

    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(ValueError, match="no kpservo header"):
        Identification.load(other)

    # an edited array fails the checksum
    edited = tmp_path / "edited.npz"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(edited, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "M.npy":
                arr = np.load(__import__("io").BytesIO(data))
                buf = __import__("io").BytesIO()
                np.save(buf, arr + 1.0)
                data = buf.getvalue()
            zout.writestr(item, data)
    with pytest.raises(ValueError, match="checksum"):
        Identification.load(edited)

    with pytest.raises(FileNotFoundError):
        Identification.load(tmp_path / "missing.npz")


def test_config_validation():
    with pytest.raises(ValueError, match="min_inliers"):
        PoseEstimatorConfig(min_inliers=2)
    with pytest.raises(ValueError, match="threshold"):
        PoseEstimatorConfig(threshold_m=-1.0)
    with pytest.raises(ValueError, match="refine"):
        PoseEstimatorConfig(refine="magic")
    with pytest.raises(ValueError):
        dataclasses.replace(IdentificationConfig(), max_seeds=2)


def test_average_still_frames_means_depth_and_keeps_persistent_holes():
    import dataclasses as dc

    from kpservo.pipeline.identification import average_still_frames
    from kpservo.rgbd import Intrinsics, RGBDFrame

    intr = Intrinsics(100.0, 100.0, 3.5, 2.5, 8, 6)
    rng = np.random.default_rng(0)
    frames = []
    for k in range(10):
        d = (1.0 + 0.01 * rng.standard_normal((6, 8))).astype(np.float32)
        d[0, 0] = 0.0  # a hole in every frame
        if k % 3 == 0:
            d[1, 1] = 0.0  # a hole in some frames
        frames.append(RGBDFrame(np.full((6, 8, 3), k, np.uint8), d, intr, float(k), k))
    avg = average_still_frames(frames)
    D = np.stack([f.depth for f in frames])
    assert avg.depth[0, 0] == 0.0
    assert avg.depth[1, 1] == pytest.approx(D[D[:, 1, 1] > 0, 1, 1].mean(), rel=1e-6)
    assert avg.depth[3, 4] == pytest.approx(D[:, 3, 4].mean(), rel=1e-6)
    assert avg.rgb is frames[0].rgb and avg.timestamp == 0.0
    with pytest.raises(ValueError, match="intrinsics"):
        other = Intrinsics(90.0, 90.0, 3.5, 2.5, 8, 6)
        average_still_frames([frames[0], dc.replace(frames[1], intrinsics=other)])
    with pytest.raises(ValueError, match="at least one"):
        average_still_frames([])


def test_refine_reference_points_removes_an_error_fixed_in_image_coordinates():
    """The reference's static depth error averages out through the sequence's poses."""
    from kpservo.pipeline.estimate import PoseEstimate
    from kpservo.pipeline.identification import refine_reference_points

    rng = np.random.default_rng(1)
    n, T = 150, 40
    xy = rng.uniform(-0.1, 0.1, (n, 2))
    X = np.c_[xy, np.zeros(n)] + [0.0, 0.0, 1.0]  # body points in I_0 (camera frame)

    def static_error(P):  # depends on where the point is seen: fixed in image coordinates
        return 0.003 * np.sin(P[:, 0] / P[:, 2] * 60.0 + 1.0) * np.cos(P[:, 1] / P[:, 2] * 45.0)

    def seen(P):  # the camera's reading: the point moved along its ray by the static error
        return P * (1.0 + static_error(P) / P[:, 2])[:, None]

    P = np.zeros((T + 1, n, 3))
    ests = []
    for k in range(T + 1):
        a = 0.0 if k == 0 else rng.uniform(-0.6, 0.6)
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shift = np.r_[rng.uniform(-0.05, 0.05, 2), 0.0] if k else np.zeros(3)
        t = np.array([0.0, 0.0, 1.0]) - R @ [0.0, 0.0, 1.0] + shift
        P[k] = seen(X @ R.T + t)
        ests.append(PoseEstimate(R, t, np.ones(n, bool), n, 0.0, True))
    valid = np.ones((T + 1, n), bool)
    before = np.abs(P[0, :, 2] - X[:, 2])
    out = refine_reference_points(P[0], valid[0], P, valid, ests)
    after = np.abs(out[:, 2] - X[:, 2])
    assert np.median(after) < 0.3 * np.median(before)
    # the refined points stay on their rays (the pixel is the precise part)
    np.testing.assert_allclose(out[:, :2] / out[:, 2:], P[0, :, :2] / P[0, :, 2:], atol=1e-6)
    # a frame that is not ok contributes nothing; too few samples leave a point unchanged
    lone = refine_reference_points(P[0], valid[0], P[:3], valid[:3], ests[:3])
    np.testing.assert_array_equal(lone, P[0].astype(np.float32))
