"""Depth calibration (vision.depthcal, scripts/calibrate_depth.py) on the simulated stereo camera:
the fit recovers the parameters the camera was given, refuses what it cannot calibrate, and the
command writes configs that load."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from kpservo.rgbd import Intrinsics
from kpservo.sim.plane import StillPlaneCamera
from kpservo.sim.render import DepthNoise, apply_depth_noise, static_depth_field
from kpservo.vision.depthcal import (
    DepthCalConfig,
    DepthCalError,
    fit_corr_length,
    fit_depth_noise,
    gaussian_corr_model,
)

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "calibrate_depth.py"
TOL = 0.2  # the acceptance: each parameter within 20 %


def _noise(sigma_px, corr_px, static, holes=0.05, bias=0.005, flying=3) -> DepthNoise:
    return DepthNoise(kind="stereo", disparity_sigma_px=sigma_px, corr_px=corr_px,
                      static_fraction=static, hole_rate=holes, scale_bias=bias,
                      flying_px=flying, focal_px=1.0)  # fmt: skip


def _capture(cam: StillPlaneCamera, n: int) -> np.ndarray:
    with cam:
        return np.stack([cam.capture().depth for _ in range(n)])


# (σ_d px, ℓ px, static share, tilt deg, a box on the plane, holes)
SETTINGS = [(0.1, 6.0, 0.7, 10.0, True, 0.05), (0.2, 4.0, 0.5, 25.0, False, 0.02)]


@pytest.mark.parametrize("sigma_px, corr_px, static, tilt, post, holes", SETTINGS)
def test_recovers_the_simulated_camera(sigma_px, corr_px, static, tilt, post, holes):
    cam = StillPlaneCamera(_noise(sigma_px, corr_px, static, holes), tilt_deg=tilt, post=post,
                           seed=7)  # fmt: skip
    cal = fit_depth_noise(_capture(cam, 30), cam.intrinsics, plane_distance_m=1.0)
    truth = {"sigma_d_px": sigma_px, "static_fraction": static, "corr_px": corr_px,
             "corr_static_px": corr_px, "corr_jitter_px": corr_px, "hole_rate": holes,
             "scale_bias": 0.005}  # fmt: skip
    for key, true in truth.items():
        got = getattr(cal, key)
        assert abs(got - true) <= TOL * true, (key, got, true)
        # the jackknife error is honest: the truth lies within a few standard errors
        assert math.isfinite(cal.se[key]) and cal.se[key] > 0, key
        assert abs(got - true) <= 5 * cal.se[key] + 0.02 * true, (key, got, true, cal.se[key])
    assert cal.sigma_jitter_px == pytest.approx(sigma_px * math.sqrt(1 - static), rel=TOL)
    assert cal.plane["tilt_deg"] == pytest.approx(tilt, abs=0.5)
    assert cal.white_share < 0.1
    if post:  # the box's edges: off-plane pixels and their flying band were masked
        assert cal.masks["used_pixels_share"] < 0.95
    json.dumps(cal.to_dict(), allow_nan=False)


def test_scale_bias_is_not_measured_without_a_distance():
    z = np.full((200, 320), 1.0, np.float32)
    D = _frames(z, 20)
    cal = fit_depth_noise(D, INTR)
    assert cal.scale_bias is None and "scale_bias" not in cal.se
    assert cal.to_dict()["scale_bias"] is None


def test_pixels_never_read_are_not_holes():
    """The OAK-D reads nothing left of its stereo overlap: that band is not the hole rate."""
    z = np.full((200, 320), 1.0, np.float32)
    D = _frames(z, 20)
    D[:, :, :40] = 0
    cal = fit_depth_noise(D, INTR)
    assert cal.hole_rate == pytest.approx(0.05, rel=0.1)
    assert cal.masks["never_read_pixels_share"] == pytest.approx(40 / 320)


def test_depth_quantum_is_removed_from_the_jitter():
    """uint16 millimetres (a recording) add (Δ f b/z²)²/12 to each reading; the fit takes it
    out again when told the quantum."""
    z = np.full((200, 320), 1.0, np.float32)
    D = _frames(z, 20, sigma_px=0.06)
    Dq = np.round(D * 1000) / 1000
    clean = fit_depth_noise(D, INTR)
    raw = fit_depth_noise(Dq, INTR)
    fixed = fit_depth_noise(Dq, INTR, depth_quantum_m=1e-3)
    # here Δ f b / z² = 0.024 px against a 0.033 px jitter: +2 % on σ_j, removed again
    assert raw.sigma_jitter_px / clean.sigma_jitter_px - 1 > 0.015
    assert fixed.sigma_jitter_px == pytest.approx(clean.sigma_jitter_px, rel=0.005)


def test_corr_length_fit_on_an_exact_gaussian():
    r2 = np.arange(0, 1601, dtype=float)
    for ell in (1.5, 4.0, 9.0):
        c = 2.5 * gaussian_corr_model(r2, ell)
        got, amp = fit_corr_length(r2, c, np.ones_like(r2), 40)
        assert got == pytest.approx(ell, rel=1e-3) and amp == pytest.approx(2.5, rel=1e-3)


# -- refusals ----------------------------------------------------------------------------

INTR = Intrinsics(317.0, 317.0, 159.5, 99.5, 320, 200)


def _frames(z, n, *, sigma_px=0.1, drift_m=0.0, seed=0) -> np.ndarray:
    noise = dataclass_noise(sigma_px)
    static = static_depth_field(noise, z.shape, seed)
    rng = np.random.default_rng(seed + 1)
    return np.stack([apply_depth_noise(z + drift_m * k, noise, rng, static) for k in range(n)])


def dataclass_noise(sigma_px) -> DepthNoise:
    return DepthNoise(kind="stereo", disparity_sigma_px=sigma_px, corr_px=6.0,
                      static_fraction=0.7, hole_rate=0.05, scale_bias=0.0, flying_px=0,
                      focal_px=INTR.fx)  # fmt: skip


def test_refuses_a_moving_scene():
    cam = StillPlaneCamera(_noise(0.1, 6.0, 0.7), width=320, height=200, tilt_deg=10,
                           drift_m_per_frame=0.0005, seed=1)  # fmt: skip
    D = _capture(cam, 20)
    with pytest.raises(DepthCalError, match="moved between frames"):
        fit_depth_noise(D, cam.intrinsics)
    # slow drift may be allowed: each frame's plane is removed, and the noise comes back
    cal = fit_depth_noise(D, cam.intrinsics, DepthCalConfig(remove_frame_planes=True))
    assert cal.sigma_d_px == pytest.approx(0.1, rel=TOL)


def test_refuses_too_few_frames_and_no_readings():
    z = np.full((200, 320), 1.0, np.float32)
    with pytest.raises(DepthCalError, match="at least 10 still frames"):
        fit_depth_noise(_frames(z, 5), INTR)
    with pytest.raises(DepthCalError, match="no depth reading"):
        fit_depth_noise(np.zeros((20, 200, 320), np.float32), INTR)
    with pytest.raises(DepthCalError, match="no depth reading"):
        fit_depth_noise(np.full((20, 200, 320), np.nan, np.float32), INTR)
    sparse = _frames(z, 20)
    sparse[:, :, 10:] = 0  # a sliver of readings only
    with pytest.raises(DepthCalError, match="nothing to calibrate"):
        fit_depth_noise(sparse, INTR)
    with pytest.raises(DepthCalError, match="do not change between frames"):
        fit_depth_noise(np.repeat(_frames(z, 1), 20, axis=0), INTR)
    with pytest.raises(DepthCalError, match="intrinsics say"):
        fit_depth_noise(_frames(z, 12)[:, :100], INTR)


@pytest.mark.parametrize("surface", ["wavy", "step", "bumps"])
def test_refuses_what_is_not_a_plane(surface):
    v, u = np.mgrid[0:200, 0:320].astype(np.float32)
    if surface == "wavy":  # a 5 mm corrugation every 150 px
        z = 1.0 + 0.005 * np.sin(2 * np.pi * u / 150)
    elif surface == "step":  # two surfaces, half the view each
        z = np.where(u < 160, 1.0, 1.3)
    else:  # random smooth bumps, 3 cm
        rng = np.random.default_rng(3)
        import cv2

        z = 1.0 + 0.03 * cv2.GaussianBlur(rng.standard_normal((200, 320)).astype(np.float32),
                                          (0, 0), 25) * 25  # fmt: skip
    with pytest.raises(DepthCalError, match="no plane"):
        fit_depth_noise(_frames(z.astype(np.float32), 20), INTR)


# -- the command -------------------------------------------------------------------------


def _script():
    spec = importlib.util.spec_from_file_location("calibrate_depth", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _check_outputs(out: Path, name: str) -> dict:
    from kpservo.batch.ablation.config import load_profile
    from kpservo.pipeline.appconfig import WorldConf
    from kpservo.sim.observe import TrackerProfile

    world = out / "world" / f"{name}.yaml"
    text = world.read_text()
    assert text.startswith("# ") and "command: python scripts/calibrate_depth.py" in text
    wc = WorldConf(**yaml.safe_load(text))
    noise = wc.build().depth_noise()
    assert noise.kind == "stereo"
    prof, _ = load_profile(str(out / "profile" / f"{name}_depth.yaml"))
    assert isinstance(prof, TrackerProfile)
    assert prof.depth_disparity_sigma_px == wc.depth_disparity_sigma_px
    assert prof.depth_stereo_corr_px == wc.depth_corr_px
    return {"world": wc, "profile": prof}


def test_command_end_to_end_on_the_sim_then_on_its_recording(tmp_path):
    """--sim (subprocess, the real command line) records its frames; --folder on that
    recording (uint16 mm) gives the same camera back; both write loadable configs."""
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONWARNINGS="ignore")
    rec = tmp_path / "rec"
    args = ["--sim", "--frames", "20", "--width", "320", "--height", "200", "--plane-distance-m",
            "1.0", "--name", "simcal", "--out-dir", str(tmp_path / "a"), "--json",
            str(tmp_path / "a.json"), "--record", str(rec), "--no-progress"]  # fmt: skip
    p = subprocess.run([sys.executable, str(SCRIPT), *args], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "sigma_d_px" in p.stdout and "true" in p.stdout
    a = _check_outputs(tmp_path / "a", "simcal")
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["truth"]["sigma_d_px"] == 0.1 and doc["calibration"]["num_frames"] == 20
    for key in ("sigma_d_px", "static_fraction", "corr_px"):
        assert doc["calibration"][key] == pytest.approx(doc["truth"][key], rel=TOL), key
    assert a["world"].depth_scale_bias == pytest.approx(0.005, rel=TOL)

    mod = _script()
    rc = mod.main(["--folder", str(rec), "--name", "fromrec", "--out-dir", str(tmp_path / "b"),
                   "--json", str(tmp_path / "b.json"), "--no-progress"])  # fmt: skip
    assert rc == 0
    b = _check_outputs(tmp_path / "b", "fromrec")
    assert b["world"].depth_scale_bias == 0.0  # no distance given: not measured
    for f in ("depth_disparity_sigma_px", "depth_static_fraction", "depth_corr_px"):
        assert getattr(b["world"], f) == pytest.approx(getattr(a["world"], f), rel=0.05), f
    assert json.loads((tmp_path / "b.json").read_text())["depth_quantum_m"] == 1e-3


def test_command_errors_are_one_clear_line(tmp_path, capsys):
    mod = _script()
    assert mod.main(["--folder", str(tmp_path / "nope")]) == 2
    assert "no such directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert mod.main(["--folder", str(tmp_path / "empty")]) == 2
    assert "neither a kpservo recording" in capsys.readouterr().err
    assert mod.main(["--sim", "--frames", "3", "--width", "64", "--height", "64"]) == 2
    assert "at least 10 still frames" in capsys.readouterr().err
    assert mod.main(["--sim", "--sim-static", "1.5"]) == 2
    assert "--sim-static" in capsys.readouterr().err
    if importlib.util.find_spec("depthai") is None:
        assert mod.main(["--oakd"]) == 2
        assert "depthai is not installed" in capsys.readouterr().err
