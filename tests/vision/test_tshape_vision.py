"""Acceptance on rendered T-shape sequences (kpservo.sim.tshape): LK accuracy over an
identification sequence, XFeat + RotRef at 90°/180°, moving-keypoint discovery."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

pytestmark = pytest.mark.slow

tshape = pytest.importorskip("kpservo.sim.tshape")
explore = pytest.importorskip("kpservo.sim.explore")

from kpservo.geometry import ransac_kabsch  # noqa: E402
from kpservo.vision.camera import back_project, sample_depth  # noqa: E402
from kpservo.vision.matchers import make_matcher  # noqa: E402
from kpservo.vision.motion import discover_moving_keypoints  # noqa: E402
from kpservo.vision.rotref import RotRefMatcher  # noqa: E402
from kpservo.vision.trackers import LKTracker, seed_points  # noqa: E402


def _np_pose(p):
    return np.asarray(p.R, np.float64), np.asarray(p.t, np.float64)


def ray_to_top_face(uv, T_cam_B, intr, z_top):
    """Body coordinates of the points where the pixel rays meet the top-face plane."""
    R, t = _np_pose(T_cam_B)
    d = np.stack(
        [(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))], axis=1
    )
    n = R[:, 2]
    s = (z_top + n @ t) / (d @ n)
    return (d * s[:, None] - t) @ R


@pytest.fixture(scope="module")
def ident():
    """The paper's identification sequence: T = 120 exploration steps, 121 frames."""
    world = tshape.TShapeWorld(tshape.TShapeConfig(seed=0))
    u = explore.explore(0, world.joint_range)
    frames, poses = [world.capture(noisy=False)], [world.body_pose_cam()]
    for k in range(len(u)):
        world.apply(u[k])
        frames.append(world.capture(noisy=False))
        poses.append(world.body_pose_cam())
    world.close()
    return world, frames, poses


def _on_body(world, frame, pose, uv):
    """(N,) bool: the seed's pixel sees the top face (depth agrees with the ray/plane hit)."""
    pB = ray_to_top_face(uv.astype(np.float64), pose, frame.intrinsics, world.config.thickness_m)
    return world.visible(pB, frame.depth, pose, tol_m=0.003), pB


def test_lk_tracks_body_points_over_the_identification_sequence(ident):
    world, frames, poses = ident
    seeds = seed_points(frames[0].rgb, 2000, min_distance=3.0)
    on, pB = _on_body(world, frames[0], poses[0], seeds)
    seeds, pB = seeds[on], pB[on]
    assert len(seeds) >= 30
    tr = LKTracker().track([f.rgb for f in frames], seeds)
    gt, _ = world.project_points(pB, poses[-1])
    v = tr.visible[-1]
    err = np.linalg.norm(tr.uv[-1] - gt, axis=1)
    assert v.mean() >= 0.9, f"{v.mean():.3f} of {len(seeds)} seeds survive"
    assert np.median(err[v]) <= 0.3, f"median error {np.median(err[v]):.3f} px"


def test_discovery_keeps_no_background_point(ident):
    world, frames, poses = ident
    mk = discover_moving_keypoints(np.stack([f.rgb for f in frames]), max_seeds=1000)
    on, _ = _on_body(world, frames[0], poses[0], mk.uv0)
    assert len(mk.uv0) >= 10
    assert on.all(), f"{(~on).sum()} background points kept"
    on_all, _ = _on_body(world, frames[0], poses[0], mk.seeds)
    assert (~on_all).sum() > 100  # the background was seeded too, and all of it dropped


@pytest.fixture(scope="module")
def turned():
    """The T at q3 = −90°, 0°, +90° (the hinge stops short of ±180°): 90° and 180° turns
    relative to the first, overhead camera."""
    cfg = tshape.TShapeConfig(seed=1, tilt_deg=0.0, yaw_deg=0.0)
    world = tshape.TShapeWorld(cfg)
    out = []
    for a in (-90.0, 0.0, 90.0):
        world.set_joint_positions(np.array([0.0, 0.0, math.radians(a)]))
        out.append(world.capture(noisy=False))
    world.close()
    return out


def _mask(frame):
    """Foreground by depth: the slab's top face is nearer than the floor (overhead view)."""
    d = frame.depth
    return (d > 0) & (d < np.median(d[d > 0]) - 0.01)


def _inliers_3d(f0, f1, kpts0, kpts1, seed=0):
    if len(kpts0) < 3:
        return 0
    z0, v0 = sample_depth(f0.depth, kpts0, method="nearest")
    z1, v1 = sample_depth(f1.depth, kpts1, method="nearest")
    P, _ = back_project(kpts0, z0, f0.intrinsics)
    Q, _ = back_project(kpts1, z1, f1.intrinsics)
    res = ransac_kabsch(jax.random.key(seed), P, Q, v0 & v1, num_hypotheses=256, threshold=0.005)
    return int(res.num_inliers) if bool(res.ok) else 0


@pytest.mark.parametrize("which", [1, 2], ids=["90deg", "180deg"])
def test_xfeat_rotref_beats_plain_xfeat_on_turned_frames(turned, which):
    ref, cur = turned[0], turned[which]
    m0, m1 = _mask(ref), _mask(cur)
    assert m0.sum() > 500 and m1.sum() > 500
    xfeat = make_matcher("xfeat", top_k=1024)
    plain = xfeat.match(ref.rgb, cur.rgb, m0, m1)
    n_plain = _inliers_3d(ref, cur, plain.kpts0, plain.kpts1)
    rr = RotRefMatcher(xfeat, num_refs=12)
    rr.set_reference(ref.rgb, m0)
    res = rr.match(cur.rgb, m1)
    n_rr = _inliers_3d(ref, cur, res.matches.kpts0, res.matches.kpts1)
    assert n_rr >= 3 * max(n_plain, 1) and n_rr >= 6, (n_rr, n_plain)
