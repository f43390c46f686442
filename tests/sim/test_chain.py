"""Serial-chain worlds (kpservo.sim.chain): MJCF, actuation, ground truth, link-id render."""

from __future__ import annotations

import dataclasses

import cv2
import mujoco
import numpy as np
import pytest

from kpservo.geometry.se3 import as_numpy, compose_np, inverse_np
from kpservo.sim import chain
from kpservo.sim.chain_mjcf import box_mesh
from kpservo.sim.chain_world import ChainWorld


def _axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Independent reference: axis and angle of a rotation from its trace and skew part."""
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / max(np.linalg.norm(w), 1e-12), float(angle)


def _mid(world: ChainWorld) -> np.ndarray:
    lo, hi = world.joint_range.T
    return (lo + hi) / 2


def _random_q(world: ChainWorld, rng: np.random.Generator) -> np.ndarray:
    lo, hi = world.joint_range.T
    return rng.uniform(lo, hi)


@pytest.fixture(scope="module")
def rrr():
    with ChainWorld(chain.arm_rrr(seed=1)) as w:
        yield w


@pytest.fixture(scope="module")
def rpr():
    with ChainWorld(chain.arm_rpr(seed=2)) as w:
        yield w


def test_named_worlds_compile_with_one_actuated_limited_joint_each(rrr, rpr):
    for w, types in ((rrr, ("hinge",) * 3), (rpr, ("hinge", "slide", "hinge"))):
        m = w.model
        assert m.njnt == m.nu == 3
        kinds = {mujoco.mjtJoint.mjJNT_HINGE: "hinge", mujoco.mjtJoint.mjJNT_SLIDE: "slide"}
        assert tuple(kinds[int(t)] for t in m.jnt_type) == types
        assert np.all(m.jnt_limited == 1)
        np.testing.assert_array_equal(m.actuator_trnid[:, 0], np.arange(3))
    # arm_rrr: waist vertical, shoulder and elbow parallel to each other, not to the waist.
    a = np.array([rrr.config.axis(i) for i in (1, 2, 3)])
    assert abs(a[0] @ a[1]) < 1e-9 and abs(abs(a[1] @ a[2]) - 1) < 1e-9


@pytest.mark.parametrize("seed", range(20))
def test_random_chains_compile_in_view(seed):
    config = chain.random_chain(seed)
    assert 2 <= config.num_joints <= 4
    assert chain.view_violation(config) is None
    assert config == chain.random_chain(seed)  # seeded
    xml, assets = chain.chain_mjcf.build_mjcf(config, chain.camera_pose(config), config.base_pose())
    m = mujoco.MjModel.from_xml_string(xml, assets)
    assert m.njnt == m.nu == config.num_joints
    assert m.nbody == config.num_joints + 2  # world, base, links


def test_random_chain_mixes_joint_types_and_sizes():
    configs = [chain.random_chain(s) for s in range(20)]
    types = {t for c in configs for t in c.joint_types}
    assert types == {"revolute", "prismatic"}
    assert {c.num_joints for c in configs} == {2, 3, 4}
    assert chain.random_chain(7, num_joints=4).num_joints == 4


@pytest.mark.parametrize("world", ["rrr", "rpr"])
def test_velocity_command_moves_exactly_that_joint(world, request):
    w = request.getfixturevalue(world)
    for j in range(w.num_inputs):
        w.reset(_mid(w))
        u = np.zeros(w.num_inputs)
        u[j] = 0.2 if j != 1 or w.config.joint_types[1] == "revolute" else 0.05
        for _ in range(3):
            q0 = w.joint_values()
            q1 = w.step(u)
            # armature-dominated inertia: coupling moves q by micro-units over 0.1 s
            np.testing.assert_allclose(q1 - q0, u * w.config.dt_s, atol=2e-5)
    w.reset(_mid(w))
    u = np.array([0.1, -0.05, 0.2])
    q0 = w.joint_values()
    np.testing.assert_allclose(w.step(u, dt=0.2) - q0, u * 0.2, atol=4e-5)


def test_joint_limit_stops_the_joint(rrr):
    rrr.reset(_mid(rrr))
    for _ in range(40):
        rrr.step(np.array([1.0, 0.0, 0.0]))
    hi = rrr.joint_range[0, 1]
    assert hi - 0.02 < rrr.joint_values()[0] < hi + 0.02  # soft limit: at the bound, not past


@pytest.mark.parametrize("world", ["rrr", "rpr"])
def test_link_poses_follow_the_declared_joints(world, request):
    w = request.getfixturevalue(world)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = _random_q(w, rng)
        w.reset(q)
        poses = w.link_poses()
        for i in range(1, w.num_inputs + 1):
            R, t = as_numpy(compose_np(inverse_np(poses[i - 1]), poses[i]))
            a, p = w.config.axis(i), w.config.joint_position_in_parent(i)
            if w.config.joint_types[i - 1] == "revolute":
                axis, angle = _axis_angle(R)
                assert abs(angle - abs(q[i - 1])) < 1e-6
                np.testing.assert_allclose(axis * np.sign(q[i - 1]), a, atol=1e-6)
                np.testing.assert_allclose(t, p, atol=1e-9)
            else:
                np.testing.assert_allclose(R, np.eye(3), atol=1e-9)
                np.testing.assert_allclose(t, p + q[i - 1] * a, atol=1e-9)
        for T_mj, T_fk in zip(poses, w.link_poses_from_q(q), strict=True):
            np.testing.assert_allclose(T_mj.R, T_fk.R, atol=1e-9)
            np.testing.assert_allclose(T_mj.t, T_fk.t, atol=1e-9)
        # the base never moves
        np.testing.assert_allclose(poses[0].t, w.link_poses_from_q(0 * q)[0].t, atol=1e-12)


def _surface_points(config, i, rng, n=400):
    centre, half = config.link_box(i)
    face = rng.integers(0, 3, n)
    s = rng.uniform(-0.9, 0.9, (n, 3))
    s[np.arange(n), face] = rng.choice([-1.0, 1.0], n)
    return centre + s @ half.T


def test_link_id_render_agrees_with_projected_link_points(rrr, rpr):
    rng = np.random.default_rng(4)
    for w in (rrr, rpr, None):
        own = w is None
        w = ChainWorld(chain.random_chain(11)) if own else w
        try:
            for _ in range(2):
                w.reset(_random_q(w, rng))
                r = w.render(noisy=False)
                assert r.link_ids.shape == r.depth.shape == (w.config.height, w.config.width)
                assert set(np.unique(r.link_ids)) <= set(range(-1, w.num_inputs + 1))
                checked = agree = 0
                for i, T in enumerate(w.link_poses()):
                    R, t = as_numpy(T)
                    pc = _surface_points(w.config, i, rng) @ R.T + t
                    uv = np.rint(w.project(pc)).astype(int)
                    z = r.depth[uv[:, 1], uv[:, 0]]
                    seen = np.abs(z - pc[:, 2]) < 1e-3  # the point is the surface drawn there
                    checked += seen.sum()
                    agree += (r.link_ids[uv[seen, 1], uv[seen, 0]] == i).sum()
                assert checked > 200
                assert agree / checked > 0.97  # the rest: pixels on a silhouette edge
        finally:
            if own:
                w.close()


def _silhouette(world, corners_cam) -> np.ndarray:
    mask = np.zeros((world.config.height, world.config.width), np.uint8)
    hull = cv2.convexHull(np.rint(world.project(corners_cam)).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    return cv2.erode(mask, np.ones((5, 5), np.uint8)).astype(bool)


def test_links_occlude_each_other_in_some_poses(rrr):
    rng = np.random.default_rng(5)
    occluded_poses = 0
    for _ in range(8):
        rrr.reset(_random_q(rrr, rng))
        ids = rrr.link_ids()
        for i, corners in enumerate(rrr.link_corners_cam()):
            inside = _silhouette(rrr, corners)
            other = ids[inside]
            if np.sum((other >= 0) & (other != i)) > 30:
                occluded_poses += 1
                break
        # every silhouette pixel shows some link (a box is convex: nothing sees through)
        all_links = np.zeros_like(ids, bool)
        for corners in rrr.link_corners_cam():
            all_links |= _silhouette(rrr, corners)
        assert np.all(ids[all_links] >= 0)
    assert occluded_poses >= 2


def test_render_depth_is_the_oak_d_model_by_default(rrr):
    cfg = rrr.config
    assert cfg.depth_noise_kind == "stereo" and cfg.depth_hole_rate == 0.05
    rrr.reset(_mid(rrr))
    clean = rrr.render(noisy=False)
    noisy = rrr.render()
    both = (clean.depth > 0) & (noisy.depth > 0) & (clean.link_ids >= 0)
    rel = noisy.depth[both] / clean.depth[both] - 1
    assert 0.0 < np.median(np.abs(rel)) < 0.02  # mm-level at ~1 m, plus the 0.5 % scale bias
    assert 0.02 < np.mean(noisy.depth == 0) < 0.12  # the holes
    assert noisy.rgb.dtype == np.uint8 and noisy.rgb.shape == (cfg.height, cfg.width, 3)


def test_joint_axes_cam_match_the_link_frames(rpr):
    rpr.reset(_mid(rpr))
    dirs, points = rpr.joint_axes_cam()
    poses = rpr.link_poses()
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    for i in range(1, 4):
        np.testing.assert_allclose(points[i - 1], poses[i].t, atol=1e-12)
        np.testing.assert_allclose(dirs[i - 1], poses[i - 1].R @ rpr.config.axis(i), atol=1e-12)


def test_box_mesh_faces_point_outward_and_atlas_regions_do_not_overlap():
    centre, half = chain.chain_mjcf.link_box([0.3, 0.5, 0.8], 0.25, 0.06)
    verts, faces, tc, side = box_mesh(centre, half)
    assert side > 0 and tc.min() >= 0 and tc.max() <= 1
    for f in faces:
        n = np.cross(verts[f[1]] - verts[f[0]], verts[f[2]] - verts[f[0]])
        assert n @ (verts[f].mean(axis=0) - centre) > 0  # counter-clockwise from outside
    boxes = [(tc[k : k + 4].min(axis=0), tc[k : k + 4].max(axis=0)) for k in range(0, 24, 4)]
    for a in range(6):
        for b in range(a + 1, 6):
            lo = np.maximum(boxes[a][0], boxes[b][0])
            hi = np.minimum(boxes[a][1], boxes[b][1])
            assert np.any(hi <= lo + 1e-12), (a, b)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("joint_types", ("revolute", "ball", "revolute")),
        ("joint_axes", ((0, 0, 1), (0, 0, 0), (0, 1, 0))),
        ("link_lengths_m", (0.2, -0.1, 0.2)),
        ("link_dirs", ((0, 0, 1), (1, 0, 0))),
        ("joint_ranges", ((-1.0, 1.0), (0.5, 0.2), (-1.0, 1.0))),
        ("joint_ranges", ((-4.0, 1.0), (-0.5, 0.2), (-1.0, 1.0))),
        ("velocity_mode", "teleport"),
        ("armature", 0.0),
        ("fovy_deg", 190.0),
        ("camera_distance_m", 0.01),
    ],
)
def test_bad_configs_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"ChainConfig\.{field}"):
        dataclasses.replace(chain.ChainConfig(), **{field: value})


def test_out_of_view_and_bad_commands_raise(rrr):
    with pytest.raises(ValueError, match="camera_distance_m"):
        ChainWorld(chain.arm_rrr(camera_distance_m=0.7))
    with pytest.raises(ValueError, match="below the ground"):
        ChainWorld(
            chain.arm_rrr(camera_distance_m=1.2, joint_ranges=((-1, 1), (-1.3, 1.3), (-1.3, 1.3)))
        )
    with pytest.raises(ValueError, match="outside the joint ranges"):
        rrr.reset(np.array([0.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="u must be"):
        rrr.step(np.zeros(2))
    with pytest.raises(ValueError, match="whole number"):
        rrr.step(np.zeros(3), dt=0.105)
