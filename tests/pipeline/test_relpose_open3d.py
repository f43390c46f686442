"""kpservo.pipeline.relpose.open3d_odometry: Open3D's hybrid RGB-D odometry recovers a known
motion between two ray-cast RGB-D frames (skips where open3d cannot be imported), and the app
says so instead of failing when open3d is missing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpservo.pipeline import relpose as rp
from kpservo.pipeline.relpose import experiment
from kpservo.rgbd import Intrinsics, RGBDFrame

INTR = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
# A room corner in camera-0 coordinates (x right, y down, z forward): planes n·X = d.
PLANES = [
    (np.array([-0.2, 0.0, 1.0]), 2.0),  # back wall, slanted
    (np.array([0.0, 1.0, 0.0]), 0.6),  # floor, 0.6 m below the camera
    (np.array([1.0, 0.0, 0.0]), -0.9),  # left wall
]


def texture(X: np.ndarray) -> np.ndarray:
    """(..., 3) scene points -> intensity in [0, 1]: smooth sinusoids of periods 8-30 cm, so
    the photometric term has gradients everywhere and no repeated pattern nearby."""
    rng = np.random.default_rng(7)
    out = np.full(X.shape[:-1], 0.5)
    for period in (0.30, 0.17, 0.11, 0.08):
        w = rng.normal(size=3)
        w *= 2 * np.pi / period / np.linalg.norm(w)
        out += 0.12 * np.sin(X @ w + rng.uniform(0, 2 * np.pi))
    return np.clip(out, 0.0, 1.0)


def render(T_c_0: np.ndarray) -> RGBDFrame:
    """Ray-cast the corner from the camera whose pose maps camera-0 points to its own:
    exact depth (metres, along z) and the texture of the nearest plane hit."""
    R, t = T_c_0[:3, :3], T_c_0[:3, 3]
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones(u.shape)], -1)
    origin = -R.T @ t  # the camera centre in camera-0 coordinates
    dirs = rays @ R  # each ray in camera-0 coordinates (R^T r, row-wise)
    s_best = np.full(u.shape, np.inf)
    for n, d in PLANES:
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - n @ origin) / denom
        s_best = np.where((s > 1e-6) & (s < s_best), s, s_best)
    X0 = origin + s_best[..., None] * dirs
    depth = s_best.astype(np.float32)  # ray z-component is 1 in the camera's own frame
    grey = (255 * texture(X0)).round().astype(np.uint8)
    return RGBDFrame(np.repeat(grey[..., None], 3, axis=-1), depth, INTR, 0.0)


@pytest.fixture(scope="module")
def o3d():
    module, reason = rp.import_open3d()
    if module is None:
        pytest.skip(f"open3d not importable: {reason}")
    return module


def test_hybrid_odometry_recovers_a_known_motion(o3d):
    """About 2° and 4 cm between the frames: Open3D's result, read as mapping frame-0 points to
    frame-1 points (the app's convention), is the true motion to < 0.1° and < 3 mm; the inverse
    reading would be off by the whole motion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.012, -0.03, 0.015]).as_matrix()
    T[:3, 3] = [0.03, -0.01, 0.025]
    frames = [render(np.eye(4)), render(T)]
    assert np.all(frames[1].depth > 0.5) and np.all(frames[1].depth < 4.0)
    odo = rp.Open3DOdometry(o3d, INTR, rp.Open3DConf(), min_depth=0.3, max_depth=4.0)
    results = odo.run(frames)
    assert results[1]["ok"]
    rot_deg, trans_m = rp.pose_errors(results[1]["T"], T)
    assert rot_deg < 0.1 and trans_m < 3e-3, (rot_deg, trans_m)
    _, inv_trans = rp.pose_errors(np.linalg.inv(results[1]["T"]), T)
    assert inv_trans > 0.03  # the test can tell the two conventions apart
    np.testing.assert_array_equal(results[0]["T"], np.eye(4))


def test_missing_open3d_is_reported_not_raised(monkeypatch):
    """Without open3d the app records why in metrics.json's ``open3d`` and goes on."""
    monkeypatch.setattr(experiment, "import_open3d", lambda: (None, "no module named open3d"))
    cfg = rp.RelativePoseConf(data_dir="/unused")
    block, err = experiment.run_open3d(cfg, None, None, None, None)
    assert block == {"available": False, "reason": "no module named open3d"} and err is None
    table = rp.format_table({"rotation_error_deg": {"median": 1.0, "p90": 2.0},
                             "translation_error_m": {"median": 0.01, "p90": 0.02},
                             "open3d": block})  # fmt: skip
    assert "not run: no module named open3d" in table
