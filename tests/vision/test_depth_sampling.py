"""Depth sampling, back-projection and colour/depth registration (kpservo.vision.camera)."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from kpservo.vision.camera import (
    DepthRegistration,
    Intrinsics,
    RGBDFrame,
    back_project,
    depth_edges,
    estimate_depth_registration,
    frame_points,
    project,
    sample_depth,
)

INTR = Intrinsics(300.0, 310.0, 79.5, 59.5, 160, 120)


def _plane_depth(h=120, w=160):
    """A tilted plane: z = 1 + 0.002 u + 0.001 v (smooth, no edge)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (1.0 + 0.002 * u + 0.001 * v).astype(np.float32)


def test_nearest_and_bilinear_match_numpy_reference():
    d = _plane_depth()
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [159, 119], size=(200, 2))
    z, ok = sample_depth(d, uv, method="nearest")
    assert ok.all()
    ref = d[np.floor(uv[:, 1] + 0.5).astype(int), np.floor(uv[:, 0] + 0.5).astype(int)]
    np.testing.assert_array_equal(z, ref)
    zb, okb = sample_depth(d, uv, method="bilinear")
    assert okb.all()
    # The plane is linear in (u, v), so bilinear interpolation is exact.
    np.testing.assert_allclose(zb, 1.0 + 0.002 * uv[:, 0] + 0.001 * uv[:, 1], rtol=1e-6)


def test_median_ignores_missing_and_matches_numpy():
    rng = np.random.default_rng(1)
    d = rng.uniform(1.0, 2.0, (40, 50)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = 0.0
    d[5, 5] = np.nan
    uv = np.array([[10.2, 12.7], [25.0, 20.0], [5.4, 4.6]])
    z, ok = sample_depth(d, uv, method="median", window=5, min_valid_fraction=0.3)
    for k, (u, v) in enumerate(uv):
        i, j = int(np.floor(v + 0.5)), int(np.floor(u + 0.5))
        patch = d[i - 2 : i + 3, j - 2 : j + 3].astype(np.float64)
        good = np.isfinite(patch) & (patch > 0)
        assert ok[k]
        assert z[k] == pytest.approx(np.median(patch[good]), rel=1e-6)


def _sample_depth_whole_image(depth, uv, method, window, min_depth, max_depth, edge, frac_min):
    """The sampler as it was written first (whole-image conversion, np.nanmedian): the
    reference that the keypoint-only gather must reproduce bit for bit."""
    h, w = depth.shape
    n = uv.shape[0]
    ok = np.all(np.isfinite(uv), axis=1)
    u = np.where(ok, uv[:, 0], -1e9)
    v = np.where(ok, uv[:, 1], -1e9)
    ok &= (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    d64 = depth.astype(np.float64)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(d64) & (d64 > max(min_depth, 0.0)) & (d64 <= max_depth)
    if method == "nearest":
        j = np.clip(np.floor(u + 0.5).astype(np.int64), 0, w - 1)
        i = np.clip(np.floor(v + 0.5).astype(np.int64), 0, h - 1)
        ok &= good[i, j]
        z = d64[i, j]
    elif method == "bilinear":
        uc, vc = np.clip(u, 0.0, w - 1.0), np.clip(v, 0.0, h - 1.0)
        j0 = np.clip(np.floor(uc).astype(np.int64), 0, w - 2)
        i0 = np.clip(np.floor(vc).astype(np.int64), 0, h - 2)
        j1, i1 = j0 + 1, i0 + 1
        a, b = np.clip(uc - j0, 0.0, 1.0), np.clip(vc - i0, 0.0, 1.0)
        corners = np.stack([d64[i0, j0], d64[i0, j1], d64[i1, j0], d64[i1, j1]], axis=1)
        cgood = np.stack([good[i0, j0], good[i0, j1], good[i1, j0], good[i1, j1]], axis=1)
        ok &= np.all(cgood, axis=1)
        corners = np.where(cgood, corners, 0.0)
        wts = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)
        z = np.sum(wts * corners, axis=1)
        if edge is not None:
            ok &= corners.max(axis=1) - corners.min(axis=1) <= edge * z
    else:
        r = window // 2
        jc = np.clip(np.floor(u + 0.5).astype(np.int64), 0, w - 1)
        ic = np.clip(np.floor(v + 0.5).astype(np.int64), 0, h - 1)
        off = np.arange(-r, r + 1)
        ii, jj = ic[:, None, None] + off[None, :, None], jc[:, None, None] + off[None, None, :]
        inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        ii, jj = np.clip(ii, 0, h - 1), np.clip(jj, 0, w - 1)
        patch = d64[ii, jj].reshape(n, -1)
        pgood = (good[ii, jj] & inside).reshape(n, -1)
        ok &= (pgood.mean(axis=1) >= frac_min) & pgood.any(axis=1)
        masked = np.where(pgood, patch, np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            z = np.nanmedian(masked, axis=1)
            if edge is not None:
                ok &= np.nanmax(masked, axis=1) - np.nanmin(masked, axis=1) <= edge * z
        z = np.where(ok, z, 0.0)
    ok &= np.isfinite(z) & (z > 0)
    out = np.zeros(n, np.float32)
    out[ok] = z[ok]
    return out, ok


@pytest.mark.parametrize("method", ["nearest", "bilinear", "median"])
@pytest.mark.parametrize("edge", [None, 0.05])
def test_keypoint_gather_reproduces_the_whole_image_sampler(method, edge):
    """Holes, NaN, inf, negative and out-of-range readings, a depth step, points on and off
    the border: the same depths and the same verdicts, exactly."""
    rng = np.random.default_rng(7)
    d = _plane_depth()
    d[:, 80:] += 0.5  # a depth edge
    bad = rng.random(d.shape)
    d[bad < 0.15] = 0.0
    d[(bad >= 0.15) & (bad < 0.18)] = np.nan
    d[(bad >= 0.18) & (bad < 0.19)] = np.inf
    d[(bad >= 0.19) & (bad < 0.2)] = -1.0
    uv = rng.uniform([-3, -3], [163, 123], size=(500, 2))
    uv[:5] = np.nan
    for window in (3, 5) if method == "median" else (5,):
        for frac in (0.3, 0.6):
            kw = dict(min_depth=0.9, max_depth=1.9, edge_threshold=edge)
            z, ok = sample_depth(d, uv, method=method, window=window, min_valid_fraction=frac, **kw)
            z_ref, ok_ref = _sample_depth_whole_image(d, uv, method, window, 0.9, 1.9, edge, frac)
            np.testing.assert_array_equal(ok, ok_ref)
            np.testing.assert_array_equal(z, z_ref)
            assert 0 < ok.sum() < len(ok)  # the scene exercises both verdicts


def test_invalid_readings_and_positions():
    d = _plane_depth()
    d[10, 10] = 0.0
    d[20, 20] = np.nan
    d[30, 30] = np.inf
    d[40, 40] = 9.0  # beyond max_depth
    uv = np.array(
        [[10, 10], [20, 20], [30, 30], [40, 40], [-1.0, 5], [5, 119.6], [np.nan, 3], [50, 50]]
    )
    for method in ("nearest", "bilinear", "median"):
        z, ok = sample_depth(d, uv, method=method, max_depth=5.0, window=1)
        np.testing.assert_array_equal(ok, [False] * 7 + [True])
        assert np.all(z[~ok] == 0) and np.all(np.isfinite(z))


def test_straddle_rejection_at_a_depth_edge():
    d = np.full((60, 80), 2.0, np.float32)
    d[:, :40] = 1.0  # edge between columns 39 and 40
    uv = np.array([[39.5, 30.0], [20.0, 30.0], [38.0, 30.0], [60.0, 30.0]])
    zb, okb = sample_depth(d, uv, method="bilinear", edge_threshold=0.05)
    np.testing.assert_array_equal(okb, [False, True, True, True])
    zb_off, okb_off = sample_depth(d, uv, method="bilinear")
    assert okb_off[0] and zb_off[0] == pytest.approx(1.5)  # the blend no surface has
    zm, okm = sample_depth(d, uv, method="median", window=7, edge_threshold=0.05)
    np.testing.assert_array_equal(okm, [False, True, False, True])  # 38 is within 3 px
    np.testing.assert_allclose(zm[okm], [1.0, 2.0])


def test_bad_arguments_raise():
    d = _plane_depth()
    with pytest.raises(ValueError, match="method"):
        sample_depth(d, np.zeros((1, 2)), method="cubic")
    with pytest.raises(ValueError, match="uv"):
        sample_depth(d, np.zeros((3,)))
    with pytest.raises(ValueError, match="window"):
        sample_depth(d, np.zeros((1, 2)), method="median", window=4)
    with pytest.raises(ValueError, match="depth"):
        sample_depth(np.zeros((2, 2, 2)), np.zeros((1, 2)))


def test_empty_input():
    z, ok = sample_depth(_plane_depth(), np.zeros((0, 2)), method="median")
    assert z.shape == (0,) and ok.shape == (0,)


def test_frame_points_round_trip_through_projection():
    rng = np.random.default_rng(2)
    d = _plane_depth()
    frame = RGBDFrame(np.zeros((120, 160, 3), np.uint8), d, INTR, 0.0)
    uv = rng.uniform([5, 5], [150, 110], size=(50, 2))
    P, ok = frame_points(frame, uv, method="bilinear")
    assert ok.all() and P.dtype == np.float32
    np.testing.assert_allclose(project(P, INTR), uv, atol=1e-3)
    z, _ = sample_depth(d, uv, method="bilinear")
    P2, _ = back_project(uv, z, INTR)
    np.testing.assert_allclose(P, P2)


def test_registration_warp_moves_depth_by_the_similarity():
    intr = Intrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
    d = np.full((120, 160), 2.0, np.float32)
    d[50:70, 60:100] = 1.0  # a box
    reg = DepthRegistration(0.9, -5.0, 3.0)
    dc = reg.warp_depth(d, intr)
    # Box corners map by u_c = 0.9 (u_d - 80) + 80 - 5, v_c = 0.9 (v_d - 60) + 60 + 3.
    uc = reg.depth_to_colour(np.array([[60.0, 50.0], [99.0, 69.0]]), intr)
    box = (dc > 0) & (dc < 1.5)
    ii, jj = np.nonzero(box)
    assert abs(jj.min() - uc[0, 0]) <= 1 and abs(jj.max() - uc[1, 0]) <= 1
    assert abs(ii.min() - uc[0, 1]) <= 1 and abs(ii.max() - uc[1, 1]) <= 1
    ci = reg.colour_intrinsics(intr)
    assert ci.fx == pytest.approx(180.0) and ci.cx == pytest.approx(75.0)
    assert DepthRegistration().warp_depth(d, intr) is not None
    with pytest.raises(ValueError):
        DepthRegistration(0.0)


def test_registration_is_recovered_from_edges():
    """Depth boxes and a colour image whose box edges sit at a known similarity of them."""
    h, w = 240, 320
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, w, h)
    rng = np.random.default_rng(3)
    truth = DepthRegistration(0.92, -6.0, 4.0)
    depths, rgbs = [], []
    for _ in range(2):
        d = np.full((h, w), 3.0, np.float32)
        rgb = np.full((h, w, 3), 128, np.uint8)
        for _ in range(6):
            u0, v0 = rng.integers(20, w - 80), rng.integers(20, h - 70)
            bw, bh = rng.integers(25, 60), rng.integers(25, 50)
            z = rng.uniform(1.0, 2.5)
            d[v0 : v0 + bh, u0 : u0 + bw] = z
            c = truth.depth_to_colour(np.array([[u0, v0], [u0 + bw - 1, v0 + bh - 1]]), intr)
            col = tuple(int(x) for x in rng.integers(0, 256, 3))
            cv2.rectangle(
                rgb, tuple(np.rint(c[0]).astype(int)), tuple(np.rint(c[1]).astype(int)), col, -1
            )
        depths.append(d)
        rgbs.append(rgb)
    reg, info = estimate_depth_registration(rgbs, depths, intr)
    assert reg.scale == pytest.approx(truth.scale, abs=0.011)
    assert reg.du == pytest.approx(truth.du, abs=1.5) and reg.dv == pytest.approx(truth.dv, abs=1.5)
    assert info["cost"] < info["cost_identity"]


def _boxes_scene(rng, h, w, reg: DepthRegistration, intr: Intrinsics):
    """(rgb, depth): depth boxes on a far wall, the colour image's boxes at ``reg`` of them,
    plus colour texture (lines) that depth does not see."""
    d = np.full((h, w), 3.0, np.float32)
    rgb = np.full((h, w, 3), 128, np.uint8)
    for _ in range(12):
        p0 = tuple(int(x) for x in rng.integers(0, [w, h]))
        p1 = tuple(int(x) for x in rng.integers(0, [w, h]))
        cv2.line(rgb, p0, p1, tuple(int(x) for x in rng.integers(0, 256, 3)), 1)
    for _ in range(6):
        u0, v0 = rng.integers(20, w - 80), rng.integers(20, h - 70)
        bw, bh = rng.integers(25, 60), rng.integers(25, 50)
        z = rng.uniform(1.0, 2.5)
        d[v0 : v0 + bh, u0 : u0 + bw] = z
        c = reg.depth_to_colour(np.array([[u0, v0], [u0 + bw - 1, v0 + bh - 1]]), intr, [z, z])
        grey = int(rng.choice([30, 230]))  # a clear edge against the wall's 128
        cv2.rectangle(
            rgb, tuple(np.rint(c[0]).astype(int)), tuple(np.rint(c[1]).astype(int)), (grey,) * 3, -1
        )
    return rgb, d


def test_registered_data_comes_out_unshifted():
    """Depth edges already on the colour edges (TUM-style registered data): the free fit may
    wander by a fraction of a pixel of cost, the gate returns the identity."""
    h, w = 240, 320
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, w, h)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        rgbs, depths = zip(*(_boxes_scene(rng, h, w, DepthRegistration(), intr) for _ in range(3)))
        reg, info = estimate_depth_registration(list(rgbs), list(depths), intr)
        assert reg.is_identity, (reg, info)
        assert not info["accepted"] and info["cost"] == info["cost_identity"]
        assert info["cost_identity"] - info["fitted"]["cost"] < 0.5
        d = depths[0]
        np.testing.assert_array_equal(reg.warp_depth(d, intr), d)


def test_unregistered_data_passes_the_gate():
    h, w = 240, 320
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, w, h)
    truth = DepthRegistration(0.9, -5.0, -2.0)
    rng = np.random.default_rng(5)
    rgbs, depths = zip(*(_boxes_scene(rng, h, w, truth, intr) for _ in range(3)))
    reg, info = estimate_depth_registration(list(rgbs), list(depths), intr)
    assert info["accepted"], info
    assert reg.scale == pytest.approx(0.9, abs=0.011) and reg.du == pytest.approx(-5.0, abs=1.5)
    # A gate set above the measured gain refuses the same fit.
    gain = info["cost_identity"] - info["cost"]
    reg2, info2 = estimate_depth_registration(
        list(rgbs), list(depths), intr, min_gain_px=gain + 0.1
    )
    assert reg2.is_identity and not info2["accepted"]
    assert info2["fitted"] == info["fitted"]
    with pytest.raises(ValueError):
        estimate_depth_registration(list(rgbs), list(depths), intr, min_gain_rel=-1.0)


def test_registration_with_a_baseline_shifts_by_parallax():
    """u_c = s (u_d - c_x) + c_x + du - s f b_x / z: a near box moves further than a far one,
    and the nearer reading wins where the two land on the same colour pixel."""
    intr = Intrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
    d = np.full((120, 160), 4.0, np.float32)
    d[40:60, 40:60] = 1.0
    d[40:60, 100:120] = 2.0
    reg = DepthRegistration(0.9, 2.0, -1.0, bx=0.05, by=-0.02)
    assert not reg.is_similarity and not reg.is_identity
    dc = reg.warp_depth(d, intr)
    for z, u0 in ((1.0, 40), (2.0, 100)):
        corners = reg.depth_to_colour(np.array([[u0, 40.0], [u0 + 19, 59.0]]), intr, [z, z])
        # By hand: shift -0.9 * 200 * 0.05 / z in u and +0.9 * 200 * 0.02 / z in v.
        assert corners[0, 0] == pytest.approx(0.9 * (u0 - 80) + 80 + 2 - 9.0 / z)
        assert corners[0, 1] == pytest.approx(0.9 * (40 - 60) + 60 - 1 + 3.6 / z)
        ii, jj = np.nonzero(np.abs(dc - z) < 1e-6)
        assert abs(jj.min() - corners[0, 0]) <= 1 and abs(jj.max() - corners[1, 0]) <= 1
        assert abs(ii.min() - corners[0, 1]) <= 1 and abs(ii.max() - corners[1, 1]) <= 1
        assert np.all(dc[ii.min() + 1 : ii.max(), jj.min() + 1 : jj.max()] == z)  # no holes
    np.testing.assert_array_equal(reg.colour_centre, [0.05, -0.02, 0.0])
    with pytest.raises(ValueError, match="depth of each pixel"):
        reg.depth_to_colour(np.zeros((1, 2)), intr)
    with pytest.raises(ValueError):
        DepthRegistration(bx=float("nan"))


def test_registration_baseline_is_recovered_from_edges():
    """Boxes at 1-2.5 m seen by a colour camera 4 cm to the side: the fit with the baseline
    free finds it, and fits the edges better than the best similarity can."""
    h, w = 240, 320
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, w, h)
    truth = DepthRegistration(0.9, 3.0, -2.0, bx=0.04)
    rng = np.random.default_rng(7)
    rgbs, depths = zip(*(_boxes_scene(rng, h, w, truth, intr) for _ in range(3)))
    sim, sim_info = estimate_depth_registration(list(rgbs), list(depths), intr)
    reg, info = estimate_depth_registration(list(rgbs), list(depths), intr, baseline=True)
    assert info["accepted"], info
    assert reg.bx == pytest.approx(0.04, abs=0.005) and abs(reg.by) <= 0.005
    assert reg.scale == pytest.approx(0.9, abs=0.011) and reg.du == pytest.approx(3.0, abs=1.5)
    assert info["cost"] < sim_info["cost"]
    assert sim.is_similarity and {"bx", "by"} <= set(info["fitted"])


def test_depth_edges_mark_the_near_side():
    d = np.full((10, 10), 2.0, np.float32)
    d[:, :5] = 1.0
    d[0, 0] = 0.0  # a hole is not an edge
    e = depth_edges(d)
    assert e[:, 4].all() and not e[:, 5].any() and e.sum() == 10
