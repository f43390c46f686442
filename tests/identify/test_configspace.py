"""discover_config_space on synthetic pose sequences (no images).

References: the generators in kpservo.identify.synthetic (NumPy float64, known planes/pivots) and a
NumPy float64 SVD for the singular values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpservo.geometry import Pose
from kpservo.identify import ConfigSpace, discover_config_space
from kpservo.identify.synthetic import (
    Sequence,
    gantry,
    planar,
    random_rotation,
    random_unit,
    rodrigues,
    six_dof,
    still,
    straight_line,
    turn_in_place,
)

NOISE_T = 1e-3  # 1 mm
NOISE_R = np.deg2rad(0.1)


def f32(x):
    return jnp.asarray(x, jnp.float32)


def discover(seq: Sequence, **kw) -> ConfigSpace:
    kw.setdefault("ref_centroid", f32(seq.centroid))
    return discover_config_space(f32(seq.R), f32(seq.t), **kw)


def in_plane(v, n):
    return v - np.dot(v, n) * n


# ---- dimensions ----------------------------------------------------------------------


@pytest.mark.parametrize("noise", [0.0, 1.0])
@pytest.mark.parametrize("seed", range(3))
def test_planar_random_plane_off_axis_pivot(seed, noise):
    rng = np.random.default_rng(seed)
    seq, n = planar(rng, noise_t=noise * NOISE_T, noise_r=noise * NOISE_R)
    cs = discover(seq)
    assert (cs.d_t, cs.d_r) == (2, 1)
    U_t, U_r = cs.concrete()
    assert U_t.shape == (3, 2) and U_r.shape == (3, 1)
    # rotation axis = plane normal; translation axes span the plane
    assert abs(float(np.dot(np.asarray(U_r[:, 0]), n))) > 0.999
    assert np.max(np.abs(n @ np.asarray(U_t))) < 0.02
    # pivot (the point the rotation stage turns about) found in the plane to a few cm
    assert np.linalg.norm(in_plane(np.asarray(cs.pivot) - seq.c0, n)) < 0.06


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_straight_line(noise):
    rng = np.random.default_rng(10)
    seq = straight_line(rng, noise_t=noise * NOISE_T, noise_r=noise * NOISE_R)
    cs = discover(seq)
    assert (cs.d_t, cs.d_r) == (1, 0)
    direction = seq.A_t[:, 0] / np.linalg.norm(seq.A_t[:, 0])
    assert abs(float(np.dot(np.asarray(cs.axes_t[:, 0]), direction))) > 0.999


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_turn_in_place_off_axis_pivot_and_raw_leak(noise):
    rng = np.random.default_rng(11)
    seq = turn_in_place(rng, noise_t=noise * NOISE_T, noise_r=noise * NOISE_R)
    n = seq.A_r[:, 0] / np.linalg.norm(seq.A_r[:, 0])
    cs = discover(seq)
    assert (cs.d_t, cs.d_r) == (0, 1)
    # nothing translates: the pivot is the turning point (in-plane), to within the
    # regulariser's 1 % pull toward the centroid (3 cm away) plus noise
    tol = 1e-3 if noise == 0 else 3e-3
    assert np.linalg.norm(in_plane(np.asarray(cs.pivot) - seq.c0, n)) < tol

    raw = discover(seq, translation_origin="raw")
    assert raw.d_r == 1
    assert raw.d_t >= 1, "raw KU translation should show the rotation leaking into translation"
    tau_raw = np.asarray(seq.t)
    tau_piv = np.asarray(jax.vmap(cs.displacement)(f32(seq.R), f32(seq.t)))
    rms_raw = np.sqrt(np.mean(np.sum((tau_raw - tau_raw.mean(0)) ** 2, axis=1)))
    rms_piv = np.sqrt(np.mean(np.sum((tau_piv - tau_piv.mean(0)) ** 2, axis=1)))
    assert rms_raw > 0.05 and rms_piv < 0.1 * rms_raw


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_gantry_3d(noise):
    seq = gantry(np.random.default_rng(12), noise_t=noise * NOISE_T, noise_r=noise * NOISE_R)
    cs = discover(seq)
    assert (cs.d_t, cs.d_r) == (3, 0)


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_full_6dof(noise):
    seq = six_dof(np.random.default_rng(13), noise_t=noise * NOISE_T, noise_r=noise * NOISE_R)
    cs = discover(seq)
    assert (cs.d_t, cs.d_r) == (3, 3)


@pytest.mark.parametrize("noise_about", ["centroid", "origin"])
@pytest.mark.parametrize("seed", range(3))
def test_still_body_with_noise_is_zero_dof(seed, noise_about):
    seq = still(
        np.random.default_rng(20 + seed), noise_t=NOISE_T, noise_r=NOISE_R, noise_about=noise_about
    )
    for mode in ("pivot", "raw"):
        cs = discover(seq, translation_origin=mode)
        assert (cs.d_t, cs.d_r) == (0, 0), (mode, cs.rms_t, cs.rms_r)


def test_still_body_away_from_reference_needs_centring():
    """Paper: constant but non-zero translations give one spurious σ unless centred."""
    rng = np.random.default_rng(30)
    T = 50
    R0, t0 = rodrigues(np.array([0.0, 0.0, 0.4])), np.array([0.1, -0.05, 0.02])
    Rs = np.array([rodrigues(rng.normal(scale=NOISE_R, size=3)) @ R0 for _ in range(T)])
    ts = t0 + rng.normal(scale=NOISE_T, size=(T, 3))
    cs = discover_config_space(f32(Rs), f32(ts))
    assert (cs.d_t, cs.d_r) == (0, 0)
    off = discover_config_space(f32(Rs), f32(ts), centre=False, translation_origin="raw")
    assert off.d_t == 1 and off.d_r == 1


def _two_level(rng, big, small, T=120):
    """Samples with RMS `big` along one random direction and `small` along an orthogonal one."""
    a = random_unit(rng)
    b = np.cross(a, random_unit(rng))
    b /= np.linalg.norm(b)
    x = rng.normal(size=T)
    y = rng.normal(size=T)
    x = (x - x.mean()) / x.std()
    y = (y - y.mean()) / y.std()
    y -= np.dot(x, y) / np.dot(x, x) * x  # exactly uncorrelated
    y /= y.std()
    return np.outer(big * x, a) + np.outer(small * y, b), a, b


@pytest.mark.parametrize("seed", range(3))
def test_noise_floor_finds_2cm_and_3deg_directions(seed):
    rng = np.random.default_rng(40 + seed)
    T = 120
    # translation: 30 cm and 2 cm RMS, 1 mm noise, no rotation
    t, _, _ = _two_level(rng, 0.30, 0.02, T)
    t += rng.normal(scale=NOISE_T, size=t.shape)
    Rs = np.array([rodrigues(rng.normal(scale=NOISE_R, size=3)) for _ in range(T)])
    cs = discover_config_space(f32(Rs), f32(t), translation_origin="raw")
    assert (cs.d_t, cs.d_r) == (2, 0)
    # rotation: 30° and 3° RMS about a body point c, 0.1° noise
    r, _, _ = _two_level(rng, np.deg2rad(30), np.deg2rad(3), T)
    c = np.array([0.2, 0.1, 1.0])
    Rs = np.array([rodrigues(ri) @ rodrigues(rng.normal(scale=NOISE_R, size=3)) for ri in r])
    ts = np.array([c - Ri @ c for Ri in Rs]) + rng.normal(scale=NOISE_T, size=(T, 3))
    cs = discover_config_space(f32(Rs), f32(ts), ref_centroid=f32(c))
    assert (cs.d_t, cs.d_r) == (0, 2)


def test_ratio_rule_paper_straight_line_with_drift():
    """σ_1/σ_2 ≥ 10, drift above the floor but no clear gap after σ_2 → rank 1 (paper III-B)."""
    rng = np.random.default_rng(50)
    T = 16
    s = np.linspace(0, 0.75, T)  # the paper's RVR traversal, 0 → 75 cm
    a, b, c = np.eye(3)
    lateral = 0.03 * np.sin(np.linspace(0, np.pi, T))  # ≈ 9 mm RMS sideways drift
    for depth_noise, floor in ((0.003, 5e-3), (0.01, 1.5e-2)):
        t = np.outer(s, a) + np.outer(lateral, b)
        t += np.outer(rng.normal(scale=depth_noise, size=T), c)
        cs = discover_config_space(f32(np.tile(np.eye(3), (T, 1, 1))), f32(t), noise_floor_t=floor)
        sv = np.asarray(cs.singular_values_t)
        assert sv[0] / sv[1] >= 10 and sv[1] / sv[2] < 10
        assert cs.d_t == 1
    # noise above the floor counts as motion: the floor must sit above the pose noise
    assert discover_config_space(f32(np.tile(np.eye(3), (T, 1, 1))), f32(t)).d_t == 3


def test_singular_values_match_numpy_float64():
    seq, _ = planar(np.random.default_rng(60), noise_t=NOISE_T, noise_r=NOISE_R)
    cs = discover(seq, translation_origin="raw")
    X = seq.t - seq.t.mean(0)
    np.testing.assert_allclose(
        cs.singular_values_t, np.linalg.svd(X, compute_uv=False), rtol=1e-4, atol=1e-6
    )
    r = np.array([np.asarray(Pose(f32(R), f32(np.zeros(3))).log()[:3]) for R in seq.R])
    np.testing.assert_allclose(
        cs.singular_values_r, np.linalg.svd(r - r.mean(0), compute_uv=False), rtol=1e-4, atol=1e-5
    )
    # principal directions: orthonormal, right-handed up to sign
    np.testing.assert_allclose(np.asarray(cs.axes_t.T @ cs.axes_t), np.eye(3), atol=1e-5)


def test_displacement_pivot_criterion_is_biased_by_random_walks():
    """The direct displacement criterion vs the default increment criterion (see docs)."""
    errs = {"displacement": [], "increment": []}
    for seed in range(6):
        seq, n = planar(np.random.default_rng(70 + seed))
        for crit in errs:
            cs = discover(seq, pivot_criterion=crit)
            errs[crit].append(np.linalg.norm(in_plane(np.asarray(cs.pivot) - seq.c0, n)))
    assert np.median(errs["increment"]) < 0.3 * np.median(errs["displacement"])


def test_pivot_with_inputs_is_exact_on_noise_free_mechanism():
    seq, n = planar(np.random.default_rng(80))
    cs = discover(seq, inputs=f32(seq.u))
    # residual from the regulariser only (1 % pull toward the centroid, 3 cm away)
    assert np.linalg.norm(in_plane(np.asarray(cs.pivot) - seq.c0, n)) < 1e-3


def _tilted(seq: Sequence, n: np.ndarray, rng, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The poses with a per-frame tilt error (``deg`` RMS per in-plane axis about the body's
    centroid, as stereo depth gives) -> (R, t)."""
    from kpservo.identify.synthetic import plane_basis

    E = plane_basis(n)
    R, t = seq.R.copy(), seq.t.copy()
    for k in range(len(R)):
        N = rodrigues(E @ rng.normal(scale=np.deg2rad(deg), size=2))
        b = R[k] @ seq.centroid + t[k]
        t[k], R[k] = N @ (t[k] - b) + b, N @ R[k]
    return R, t


def test_pivot_is_not_moved_by_per_frame_tilt_noise():
    """Per-frame tilt errors of the pose estimates (1° about in-plane axes through the body's
    centroid, what stereo depth gives) leave the pivot where it is: the pivot is solved from
    the rotations projected onto the discovered rotation space (before the projection the
    same sequences gave 19–27 mm)."""
    errs = []
    for seed in range(8):
        rng = np.random.default_rng(90 + seed)
        seq, n = planar(rng)
        R, t = _tilted(seq, n, rng, 1.0)
        cs = discover_config_space(
            f32(R), f32(t), ref_centroid=f32(seq.centroid), inputs=f32(seq.u),
            noise_floor_r=2e-2,
        )  # fmt: skip
        assert (int(cs.d_t), int(cs.d_r)) == (2, 1)
        errs.append(np.linalg.norm(in_plane(np.asarray(cs.pivot) - seq.c0, n)))
    assert max(errs) < 3e-3, errs


def test_commands_tell_motion_from_pose_noise_above_the_floor():
    """Per-frame tilt noise of 2° RMS (above the 1.15° floor of tracked poses) reads as two
    more rotation directions by the SVD alone; the commands explain none of its increments
    (R² ≈ 0 against ≈ 1 for the hinge), so with them the space is the mechanism's."""
    for seed in range(4):
        rng = np.random.default_rng(110 + seed)
        seq, n = planar(rng)
        R, t = _tilted(seq, n, rng, 2.0)
        kw = dict(ref_centroid=f32(seq.centroid), inputs=f32(seq.u), noise_floor_r=2e-2)
        cs = discover_config_space(f32(R), f32(t), **kw)
        assert (int(cs.d_t), int(cs.d_r)) == (2, 1)
        off = discover_config_space(f32(R), f32(t), min_explained=0.0, **kw)
        assert int(off.d_r) > 1  # the paper's rule alone counts the noise


def test_commands_test_survives_a_turn_past_180_degrees():
    """log R wraps at π; the test reads per-step increments log(R_{k+1} R_kᵀ), which do not."""
    rng = np.random.default_rng(5)
    u = np.abs(rng.normal(size=(120, 1))) + 0.5  # always turning one way: ~6 rad in all
    seq = turn_in_place(rng, u=u, noise_t=NOISE_T, noise_r=NOISE_R)
    assert 0.05 * np.sum(u) > 2 * np.pi  # the turn wraps log R at least once
    cs = discover(seq, inputs=f32(seq.u))
    assert (int(cs.d_t), int(cs.d_r)) == (0, 1)


# ---- the map f and its way back ------------------------------------------------------


def test_to_config_to_pose_round_trip_on_subspace():
    seq, _ = planar(np.random.default_rng(90))
    cs = discover(seq, inputs=f32(seq.u))
    R, t = f32(seq.R), f32(seq.t)
    q = cs.to_configs(R, t)
    assert q.shape == (len(seq.R), 6)
    np.testing.assert_array_equal(np.asarray(q)[:, [2, 4, 5]], 0.0)
    np.testing.assert_allclose(q[0], 0.0, atol=1e-6)  # reference pose ↦ 0
    for k in (5, 40, 100):
        pose = cs.to_pose(q[k])
        # planar poses lie on the identified subspace: the way back recovers them
        np.testing.assert_allclose(pose.R, R[k], atol=2e-5)
        np.testing.assert_allclose(pose.t, t[k], atol=2e-5)
        np.testing.assert_allclose(cs.to_config(pose.R, pose.t), q[k], atol=2e-5)


def test_to_pose_ignores_inactive_entries_and_round_trips():
    seq, _ = planar(np.random.default_rng(91))
    cs = discover(seq)
    q = jnp.array([0.05, -0.02, 9.0, 0.3, 9.0, 9.0])
    pose = cs.to_pose(q)
    q_back = cs.to_config(pose.R, pose.t)
    np.testing.assert_allclose(q_back, jnp.where(cs.mask, q, 0.0), atol=2e-5)


def test_trim_pad_and_concrete_view():
    seq, _ = planar(np.random.default_rng(92))
    cs = discover(seq)
    assert isinstance(cs.d_t, int) and isinstance(cs.d_r, int) and cs.d == 3
    q = cs.to_configs(f32(seq.R), f32(seq.t))
    qd = cs.trim(q)
    assert qd.shape == (q.shape[0], 3)
    np.testing.assert_array_equal(cs.pad(qd), q)
    np.testing.assert_array_equal(cs.pad(cs.trim(q[7])), q[7])
    with pytest.raises(ValueError, match="pad expects"):
        cs.pad(jnp.zeros(4))
    with pytest.raises(ValueError, match="trim expects"):
        cs.trim(jnp.zeros(5))


def test_pivot_compensation_consistent_for_new_poses():
    """to_config applies the same compensation to a pose outside the training sequence."""
    rng = np.random.default_rng(93)
    seq, n = planar(rng)
    cs = discover(seq, inputs=f32(seq.u))
    # new pose: pure turn about the pivot by 1 rad (far outside the training range)
    R = rodrigues(1.0 * n)
    t = seq.c0 - R @ seq.c0
    q = np.asarray(cs.to_config(f32(R), f32(t)))
    assert np.linalg.norm(q[:3]) < 2e-3  # no translation leak
    assert abs(abs(q[3]) - 1.0) < 1e-4
    q_raw = np.asarray(discover(seq, translation_origin="raw").to_config(f32(R), f32(t)))
    assert np.linalg.norm(q_raw[:3]) > 0.1


# ---- batch form, validity, errors ----------------------------------------------------


def test_jit_and_vmap_over_worlds_with_different_dimensions():
    rng = np.random.default_rng(94)
    seqs = [
        planar(rng, T=60)[0],
        straight_line(rng, T=60),
        still(rng, T=60, noise_t=NOISE_T, noise_r=NOISE_R),
    ]
    R = jnp.stack([f32(s.R) for s in seqs])
    t = jnp.stack([f32(s.t) for s in seqs])
    c = jnp.stack([f32(s.centroid) for s in seqs])
    batched = jax.jit(jax.vmap(lambda R, t, c: discover_config_space(R, t, ref_centroid=c)))(
        R, t, c
    )
    assert batched.axes_t.shape == (3, 3, 3) and batched.mask_t.shape == (3, 3)
    for i, s in enumerate(seqs):
        single = discover(s)
        np.testing.assert_array_equal(batched.mask_t[i], single.mask_t)
        np.testing.assert_array_equal(batched.mask_r[i], single.mask_r)
    np.testing.assert_array_equal(np.sum(batched.mask_t, 1), [2, 1, 0])
    np.testing.assert_array_equal(np.sum(batched.mask_r, 1), [1, 0, 0])
    q = jax.vmap(lambda cs, R, t: cs.to_config(R, t))(batched, R[:, 5], t[:, 5])
    assert q.shape == (3, 6)


def test_invalid_frames_are_ignored():
    rng = np.random.default_rng(95)
    seq, _ = planar(rng, T=80)
    R, t = np.array(seq.R), np.array(seq.t)
    bad = np.zeros(len(R), bool)
    bad[[3, 17, 50]] = True
    R_bad, t_bad = R.copy(), t.copy()
    R_bad[bad] = random_rotation(rng)
    t_bad[bad] = 5.0
    a = discover_config_space(
        f32(R_bad),
        f32(t_bad),
        ref_centroid=f32(seq.centroid),
        valid=jnp.asarray(~bad),
        pivot_criterion="displacement",
    )
    b = discover_config_space(
        f32(R[~bad]), f32(t[~bad]), ref_centroid=f32(seq.centroid), pivot_criterion="displacement"
    )
    np.testing.assert_allclose(a.singular_values_t, b.singular_values_t, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a.pivot, b.pivot, atol=1e-4)
    assert (a.d_t, a.d_r) == (b.d_t, b.d_r) == (2, 1)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="rotations"):
        discover_config_space(jnp.zeros((5, 3)), jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match="translations"):
        discover_config_space(jnp.tile(jnp.eye(3), (5, 1, 1)), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least 2"):
        discover_config_space(jnp.eye(3)[None], jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="translation_origin"):
        discover_config_space(
            jnp.tile(jnp.eye(3), (5, 1, 1)), jnp.zeros((5, 3)), translation_origin="camera"
        )
    with pytest.raises(ValueError, match="inputs"):
        discover_config_space(
            jnp.tile(jnp.eye(3), (5, 1, 1)), jnp.zeros((5, 3)), inputs=jnp.zeros((5, 2))
        )
