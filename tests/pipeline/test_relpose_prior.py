"""The relative-pose fit's per-match depth prior (``reprojection.prior_shift_px``): a depth
error that varies over the image cancels for points that stay put and not for points that move
across it; with the prior's σ growing with each match's image shift, the pixels take over where
the depth disagrees with itself. Off (0) it is the one-σ prior, bit for bit."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from kpservo.pipeline import relpose as rp
from kpservo.rgbd import Intrinsics

INTR = Intrinsics(520.0, 520.0, 320.0, 240.0, 640, 480)


def turned_scene():
    """A textured wall 1.5-2.5 m away, the camera turned 12° about y (and moved 2 cm), frame
    1's depth 3 % long at the right edge and 3 % short at the left (a spatially varying Kinect
    bias); frame 0's depth exact."""
    rng = np.random.default_rng(4)
    uv0 = rng.uniform([40, 40], [600, 440], (300, 2))
    z0 = rng.uniform(1.5, 2.5, 300)
    P = np.column_stack(
        [(uv0[:, 0] - INTR.cx) / INTR.fx * z0, (uv0[:, 1] - INTR.cy) / INTR.fy * z0, z0]
    )
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians([0.0, 12.0, 0.0])).as_matrix()
    T[:3, 3] = [0.02, 0.0, 0.0]
    X = P @ T[:3, :3].T + T[:3, 3]
    uv1 = np.column_stack(
        [INTR.fx * X[:, 0] / X[:, 2] + INTR.cx, INTR.fy * X[:, 1] / X[:, 2] + INTR.cy]
    )
    keep = np.all((uv1 > 0) & (uv1 < [640, 480]), axis=1)
    z1 = X[:, 2] * (1.0 + 0.03 * (uv1[:, 0] - INTR.cx) / INTR.cx)
    shift = np.linalg.norm(uv1 - uv0, axis=1)
    return P[keep], uv1[keep], z1[keep], shift[keep], T


def fit(pc: rp.ReprojectionConf, P, uv, z, shift):
    T, _, ok = rp.fit_pose_reprojection(
        jax.random.key(0), P, uv, z, np.ones(len(P), bool), INTR, None,
        rp.RansacConf(threshold_m=0.05), pc, shift,
    )  # fmt: skip
    assert ok
    return T


def test_prior_that_grows_with_the_shift_lets_the_pixels_overrule_a_varying_depth_bias():
    P, uv, z, shift, T_true = turned_scene()
    pc = rp.ReprojectionConf()
    e_one = rp.pose_errors(fit(pc, P, uv, z, shift), T_true)
    e_shift = rp.pose_errors(
        fit(dataclasses.replace(pc, prior_shift_px=50.0), P, uv, z, shift), T_true
    )
    assert e_shift[0] < 0.5 * e_one[0] and e_shift[1] < 0.5 * e_one[1], (e_one, e_shift)


def test_prior_shift_off_is_the_one_sigma_prior():
    P, uv, z, shift, _ = turned_scene()
    pc = rp.ReprojectionConf()
    np.testing.assert_array_equal(fit(pc, P, uv, z, shift), fit(pc, P, uv, z, None))
