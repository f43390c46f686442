"""The ignore-lens switch (``tshape_run.LensIgnored``, ``servo_seeds.py --ignore-lens``): frames
rendered through the world's lens reach the pipeline labelled as pinhole frames, and on the
barrel world that costs per-frame pose accuracy that the lens model recovers."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from kpservo.pipeline.appconfig import world_config  # noqa: E402
from kpservo.pipeline.identification import IdentificationConfig, run_identification  # noqa: E402
from kpservo.pipeline.tshape_run import LensIgnored, identification_pose_errors  # noqa: E402
from kpservo.sim.explore import ExploreConfig, explore  # noqa: E402
from kpservo.sim.tshape import TShapeWorld  # noqa: E402

WORLD = "tshape_oakd_barrel"


def test_barrel_world_is_the_default_world_through_a_lens():
    lens, default = world_config(WORLD, seed=3), world_config("tshape_oakd", seed=3)
    assert lens.intrinsics().distortion.coeffs == (-0.25, 0.05, 0.0, 0.0)
    assert lens.intrinsics().pinhole() == default.intrinsics()
    assert lens.depth_noise() == default.depth_noise()
    assert lens.plane_angles_rad() == default.plane_angles_rad()


def test_lens_ignored_keeps_the_raw_pixels_and_drops_the_lens_model():
    with TShapeWorld(world_config(WORLD, seed=0)) as world:
        camera = LensIgnored(world)
        assert not world.intrinsics.is_pinhole  # the renderer's camera has the lens...
        assert camera.intrinsics.is_pinhole  # ...the pipeline's has only its K
        assert camera.intrinsics == world.intrinsics.pinhole()
        world.reset(qpos=np.array([0.03, -0.02, 0.4]))
        raw = world.capture()
        world.reset(qpos=np.array([0.03, -0.02, 0.4]))  # same state, same noise draws
        seen = camera.capture()
    assert raw.intrinsics == world.intrinsics
    assert seen.intrinsics == camera.intrinsics
    np.testing.assert_array_equal(seen.rgb, raw.rgb)  # still the lens's image, not undistorted
    np.testing.assert_array_equal(seen.depth, raw.depth)
    # the barrel's corners (rays outside the rendering) are black without depth in both
    assert seen.depth[0, 0] == 0 and seen.rgb[0, 0].tolist() == [0, 0, 0]


def _in_plane_scale(ident, true_poses, points_body) -> float:
    """Median over frames of |estimated| / |true| in-plane displacement of the body's centroid
    (frames that moved it > 2 cm): above 1 where the estimate overstates the motion."""
    R0, t0 = np.asarray(true_poses[0].R), np.asarray(true_poses[0].t)
    n = R0[:, 2]
    c_hat = np.asarray(ident.P0)[np.asarray(ident.valid0, bool)].mean(0)
    c = c_hat * float(n @ (points_body[:, 2].mean() * n + t0)) / float(n @ c_hat)
    ratios = []
    for k in range(1, len(true_poses)):
        if not ident.pose_ok[k]:
            continue
        Rk, tk = np.asarray(true_poses[k].R), np.asarray(true_poses[k].t)
        D = Rk @ R0.T
        est = ident.rotations[k] @ c_hat + ident.translations[k] - c_hat
        true = D @ c + tk - D @ t0 - c
        est, true = est - (est @ n) * n, true - (true @ n) * n
        if np.linalg.norm(true) > 0.02:
            ratios.append(np.linalg.norm(est) / np.linalg.norm(true))
    return float(np.median(ratios))


def _identify(cfg, ignore_lens: bool, steps: int = 40):
    """A short identification as ``run_tshape`` makes it -> (Identification, per-frame errors,
    in-plane scale)."""
    with TShapeWorld(cfg) as world:
        points_body = world.top_face_points(200, seed=1)
        world.reset(qpos=np.zeros(3))
        commands = explore(cfg.seed, world.joint_range, np.zeros(3),
                           ExploreConfig(steps=steps, dt_s=cfg.dt_s))  # fmt: skip
        camera = LensIgnored(world) if ignore_lens else world
        true_poses = []
        ident, _ = run_identification(
            camera, world, commands, cfg.dt_s, IdentificationConfig(seed=cfg.seed),
            on_frame=lambda frame, u: true_poses.append(world.body_pose_cam()),
        )  # fmt: skip
        errors = identification_pose_errors(ident, true_poses, points_body)
        return ident, errors, _in_plane_scale(ident, true_poses, points_body)


@pytest.fixture(scope="module")
def short_identifications():
    """A 40-step identification of the barrel world (seed 0) with the lens model and with the
    lens ignored: the same commands, frames and noise draws, only the intrinsics differ."""
    cfg = world_config(WORLD, seed=0)
    return {"lens": _identify(cfg, False), "ignored": _identify(cfg, True)}


@pytest.mark.slow  # ~25 s here (two identifications, the estimator's first compile)
def test_ignoring_the_lens_costs_rotation_accuracy_and_shrinks_in_plane_motion(
    short_identifications,
):
    (ident, err, scale), (ident_nl, err_nl, scale_nl) = (
        short_identifications[k] for k in ("lens", "ignored")
    )
    assert not ident.reference.intrinsics.is_pinhole  # the pipeline got the lens...
    assert ident_nl.reference.intrinsics.is_pinhole  # ...or only the pinhole
    assert ident.dims == ident_nl.dims == (2, 1)  # dims survive the lens, pose accuracy not:
    assert len(err["tilt_deg"]) >= 30 and len(err_nl["tilt_deg"]) >= 30
    med = {k: (float(np.median(err[k])), float(np.median(err_nl[k]))) for k in err}
    print({k: f"{a:.3f} with the lens model, {b:.3f} without" for k, (a, b) in med.items()})
    # seen here: about the normal 0.019 vs 0.085 deg, tilt 0.23 vs 0.49 deg
    for k in ("about_normal_deg", "tilt_deg"):
        assert med[k][1] > 1.5 * med[k][0], k
    # Barrel distortion pulls raw pixels toward the centre, so taken as ideal they understate
    # in-plane motion (seen: 1.0038 vs 1.008, the latter the depth camera's +0.5 % scale bias
    # and more); in the 20-seed run this offsets the bias, which is why the in-plane error's
    # median is lower with the lens ignored.
    print(f"in-plane displacement scale: {scale:.4f} with the lens model, {scale_nl:.4f} without")
    assert scale > 1.0 and scale_nl < scale - 0.002
