"""The Sturm-style kinematic baseline (kpservo.identify.sturm) on synthetic trajectories with
a known joint, independent of the sim worlds."""

from __future__ import annotations

import numpy as np
import pytest
from _sturm_data import relative_trajectory

from kpservo.identify import sturm
from kpservo.identify.metrics import axis_angle_error_deg, line_distance
from kpservo.identify.synthetic import random_rotation, random_unit, rodrigues


def _best(R, t, **kw):
    fits = {k: sturm.fit_model(k, R, t, **kw) for k in sturm.MODELS}
    return min(fits, key=lambda k: fits[k].bic), fits


@pytest.mark.parametrize("seed", range(3))
def test_revolute_pair_with_noise_and_outliers(seed):
    R, t, a, c = relative_trajectory("revolute", np.random.default_rng(seed))
    kind, fits = _best(R, t)
    assert kind == "revolute"
    f = fits["revolute"]
    assert axis_angle_error_deg(f.axis, a) < 1.0
    assert line_distance(f.point, f.axis, c, a) < 0.005
    assert 0.0 < f.outlier_ratio < 0.15  # about 5 % of frames are outliers


@pytest.mark.parametrize("seed", range(3))
def test_prismatic_pair_with_noise_and_outliers(seed):
    R, t, a, _ = relative_trajectory("prismatic", np.random.default_rng(seed), amp=0.15)
    kind, fits = _best(R, t)
    assert kind == "prismatic"
    assert axis_angle_error_deg(fits["prismatic"].axis, a) < 1.0
    # the latent configuration follows the sliding (±0.15 m; 5–95 % spans 0.296 m of a sine)
    lo, hi = np.percentile(fits["prismatic"].q, [5, 95])
    assert hi - lo == pytest.approx(0.296, abs=0.02)


@pytest.mark.parametrize("seed", range(3))
def test_rigid_pair_with_noise_and_outliers(seed):
    R, t, _, _ = relative_trajectory("rigid", np.random.default_rng(seed))
    kind, fits = _best(R, t)
    assert kind == "rigid"


def test_without_the_latent_penalty_a_still_pair_looks_prismatic():
    # Why SturmConfig.latent_penalty exists: each frame's q_k absorbs its noise along the axis.
    R, t, _, _ = relative_trajectory("rigid", np.random.default_rng(0))
    kind, _ = _best(R, t, config=sturm.SturmConfig(latent_penalty=0.0))
    assert kind != "rigid"


def test_large_radius_small_motion():
    """The known failure mode. Radius 2 m: a ±3° swing is still found (revolute, axis within
    5°, axis line within 5 cm); at ±0.5–1° the arc is nearly straight and orientation barely
    changes, so the axis degrades to tens of degrees or the pair is called prismatic."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        R, t, a, c = relative_trajectory("revolute", rng, radius=2.0, amp=np.radians(3))
        kind, fits = _best(R, t)
        assert kind == "revolute"
        f = fits["revolute"]
        assert axis_angle_error_deg(f.axis, a) < 5.0
        assert line_distance(f.point, f.axis, c, a) < 0.05
    failures = 0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        R, t, a, _ = relative_trajectory("revolute", rng, radius=2.0, amp=np.radians(0.5), so=0.02)
        kind, fits = _best(R, t)
        failures += kind != "revolute" or axis_angle_error_deg(fits[kind].axis, a) > 10
    assert failures >= 2


def _chain_parts(rng, T=100, sp=0.002, so=0.005):
    """Base (still, at a random pose), link 1 on a revolute joint, link 2 on a prismatic joint
    of link 1: absolute part poses (3, T, ...) in the camera frame with noise."""
    Rb, tb = random_rotation(rng), np.array([0.0, 0.0, 1.2])
    a1, c1 = random_unit(rng), tb + rng.normal(scale=0.1, size=3)
    e2 = random_unit(rng)  # in link 1's frame
    s = np.linspace(0, 1, T)
    q1 = 0.9 * np.sin(2 * np.pi * 1.1 * s)
    q2 = 0.12 * np.sin(2 * np.pi * 1.7 * s + 1.0)
    R, t = np.empty((3, T, 3, 3)), np.empty((3, T, 3))
    off = np.array([0.25, 0.0, 0.0])
    for k in range(T):
        A = rodrigues(q1[k] * a1)
        R[0, k], t[0, k] = Rb, tb
        R[1, k], t[1, k] = A @ Rb, c1 + A @ (tb - c1)
        R[2, k], t[2, k] = R[1, k], t[1, k] + R[1, k] @ (off + q2[k] * e2)
    R = np.einsum("ptij,ptjk->ptik", _noise_rot(rng, R.shape[:2], so), R)
    t = t + rng.normal(scale=sp, size=t.shape)
    return R, t, (a1, c1), Rb @ e2


def _noise_rot(rng, shape, so):
    r = rng.normal(scale=so, size=(*shape, 3))
    return np.array([rodrigues(v) for v in r.reshape(-1, 3)]).reshape(*shape, 3, 3)


@pytest.mark.parametrize("seed", range(2))
def test_spanning_tree_recovers_a_three_part_chain(seed):
    rng = np.random.default_rng(seed)
    R, t, (a1, c1), e2_cam0 = _chain_parts(rng)
    # parts given out of chain order: [link 2, base, link 1]
    order = [2, 0, 1]
    tree = sturm.learn_kinematic_tree(R[order], t[order], root=1)
    edges = {(e.parent, e.child): e for e in tree.edges}
    assert set(edges) == {(1, 2), (2, 0)}
    rev, pri = edges[1, 2], edges[2, 0]
    assert rev.joint_type == "revolute" and pri.joint_type == "prismatic"
    assert axis_angle_error_deg(rev.axis_cam, a1) < 2.0
    assert line_distance(rev.point_cam, rev.axis_cam, c1, a1) < 0.01
    # prismatic axis in the camera frame at frame 0, where link 1 is at q1 = 0
    assert axis_angle_error_deg(pri.axis_cam, e2_cam0) < 2.0
    for e in tree.edges:  # the sign convention: largest component positive
        assert e.axis_cam[np.argmax(np.abs(e.axis_cam))] > 0
    # the base and link 2 are not adjacent: their best model costs more than either joint
    assert tree.pair_cost[1, 0] > max(tree.pair_cost[1, 2], tree.pair_cost[2, 0])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="unknown model"):
        sturm.fit_model("ball", np.tile(np.eye(3), (5, 1, 1)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="P >= 2"):
        sturm.learn_kinematic_tree(np.tile(np.eye(3), (1, 5, 1, 1)), np.zeros((1, 5, 3)))
    with pytest.raises(ValueError, match="sigma_pos_m"):
        sturm.SturmConfig(sigma_pos_m=0.0)
