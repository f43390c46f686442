"""The identification a perfect ``identify_articulated`` would give on chain tracks, from the
ground truth: for testing the chain servo (``control.chain_servo``) apart from identification.

Groups are the true links (node i = link i, node 0 the base with the ground), frame-0 points the
true positions of the keypoints at the tracks' frame 0, every joint its true type and axis in the
camera frame at frame 0 (``ConfigSpace`` with one active direction; a revolute's pivot on the
axis line, a prismatic's the child's keypoint centroid, as the identification's pivot
compensation puts it: the raw translation would carry the rotation noise of the link's pose
times its distance from the camera), so q = the true joint value minus its frame-0 value,
and M = I (q̇ = u).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from kpservo.geometry.se3 import as_numpy
from kpservo.identify.articulated import ArticulatedModel, Joint
from kpservo.identify.configspace import ConfigSpace
from kpservo.identify.segment import Segmentation


def _basis(a: np.ndarray) -> np.ndarray:
    """(3, 3) orthonormal columns, the first ``a``."""
    a = a / np.linalg.norm(a)
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    b = np.cross(a, helper)
    b /= np.linalg.norm(b)
    return np.column_stack([a, b, np.cross(a, b)])


def _space(kind: str, axis: np.ndarray, point: np.ndarray, centroid: np.ndarray) -> ConfigSpace:
    on = np.array([True, False, False])
    off = np.zeros(3, bool)
    basis = _basis(np.asarray(axis, float))
    z = jnp.zeros(3)
    rev = kind == "revolute"
    return ConfigSpace(
        axes_t=jnp.asarray(basis), axes_r=jnp.asarray(basis),
        mask_t=jnp.asarray(off if rev else on), mask_r=jnp.asarray(on if rev else off),
        singular_values_t=z, singular_values_r=z, rms_t=z, rms_r=z,
        pivot=jnp.asarray(point if rev else centroid, jnp.float32),
        mean_t=z, mean_r=z, origin_t=z, origin_r=z,
    )  # fmt: skip


def model_from_truth(world, tracks) -> ArticulatedModel:
    """``ArticulatedModel`` of ``tracks`` (``sim.chain_tracks``) of ``world``'s chain from the
    ground truth (module docstring). Keypoints in the tracks' order."""
    n = world.config.num_joints
    T = tracks.q.shape[0]
    poses = world.link_poses_from_q(tracks.q[0])
    Rl = np.array([as_numpy(p)[0] for p in poses])
    tl = np.array([as_numpy(p)[1] for p in poses])
    lab = np.asarray(tracks.labels)
    points0 = np.einsum("nab,nb->na", Rl[lab], tracks.points_link) + tl[lab]
    seg = Segmentation(
        labels=lab, num_groups=n + 1, R=tracks.R, t=tracks.t, pose_ok=np.ones((n + 1, T), bool),
        moving=np.arange(n + 1) > 0, points0=points0, fit_fraction=np.ones(len(lab)),
    )  # fmt: skip
    joints = []
    for i in range(1, n + 1):
        kind = tracks.joint_types[i - 1]
        axis, point = tracks.axes_cam[i - 1], tracks.points_cam[i - 1]
        q = (tracks.q[:, i - 1] - tracks.q[0, i - 1])[:, None]
        joints.append(Joint(
            i - 1, i, kind, int(kind == "revolute"), int(kind == "prismatic"), axis,
            point if kind == "revolute" else None, q, np.ones(T, bool), 0.0,
            _space(kind, axis, point, points0[lab == i].mean(axis=0)),
        ))  # fmt: skip
    q = tracks.q - tracks.q[0]
    return ArticulatedModel(
        seg, np.arange(n + 1), joints, np.ones((n + 1, n + 1), int), np.zeros((n + 1, n + 1)),
        q, np.arange(n), np.ones(T, bool), np.eye(n), None,
    )  # fmt: skip
