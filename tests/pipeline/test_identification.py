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
