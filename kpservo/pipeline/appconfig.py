"""Structured configs of the Hydra apps (``experiments/identify.py``, ``experiments/servo.py``).

Dataclasses registered in Hydra's ConfigStore, so a typo, a wrong type or an unknown key fails
at start-up with Hydra's message; ``build`` adds the range checks (negative gains, fewer than
3 keypoints, ...) by building the pipeline's own frozen configs, which raise ``ValueError``, and
itself refuses NaN/inf anywhere and keys that a "+key=value" override slipped past the schema.
Plain values, never config objects, reach jitted code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from pathlib import Path

from omegaconf import MISSING  # noqa: F401  (re-exported for apps)

from kpservo.confcheck import check_finite, unknown_keys
from kpservo.control import PIXEL_SERVO, ControllerConfig
from kpservo.pipeline.estimate import PoseEstimatorConfig
from kpservo.pipeline.identification import DepthSamplingConfig, IdentificationConfig
from kpservo.pipeline.servo import ServoConfig
from kpservo.pipeline.tshape_run import SceneConfig
from kpservo.sim.explore import ExploreConfig
from kpservo.sim.tshape import TShapeConfig

_EST = PoseEstimatorConfig()  # the estimator's defaults (written in pipeline/estimate.py only)
_IDENT = IdentificationConfig()  # the identification's (pipeline/identification/config.py)


@dataclasses.dataclass
class WorldConf:
    """The simulated T-shape (see kpservo.sim.tshape.TShapeConfig for every field)."""

    name: str = "tshape"
    seed: int = 0  # plane orientation, textures, start/goal, noise
    width: int = 640  # pixels
    height: int = 400  # pixels
    fovy_deg: float = 35.0  # vertical field of view; 35° makes the T ~130 px wide at 1 m
    lens_model: str = "brown_conrady"  # "brown_conrady" or "fisheye" (kpservo.lens)
    # the lens the frames are rendered through, OpenCV's order ([] = pinhole; sim.camera.LensWarp)
    lens_coeffs: list[float] = field(default_factory=list)
    camera_distance_m: float = 1.0  # camera to plane centre
    tilt_deg: float | None = None  # plane tilt vs the optical axis (None: drawn ≤ max_tilt_deg)
    max_tilt_deg: float = 30.0
    yaw_deg: float | None = None  # joint axes vs camera axes (None: drawn)
    slide_range_m: float = 0.08  # slides limited to ±this
    hinge_range_deg: float = 120.0  # hinge limited to ±this
    dt_s: float = 0.1  # control interval
    substeps: int = 10  # physics steps per control interval
    depth_sigma_rel: float = 0.02  # depth noise σ/z (OAK-D-like 2 %)
    depth_noise_kind: str = "iid"  # "iid", "correlated" (stress) or "stereo" (OAK-D-like)
    depth_corr_px: float = 8.0  # correlation length of the correlated/stereo fields, pixels
    depth_hole_rate: float = 0.0  # fraction of depth pixels with no reading
    # the stereo kind (kpservo.sim.render.DepthNoise: model, defaults and their sources)
    depth_disparity_sigma_px: float = 0.1  # σ_d, pixels
    depth_baseline_m: float = 0.075  # stereo baseline (OAK-D Pro)
    depth_static_fraction: float = 0.7  # share of the disparity variance fixed for the camera
    depth_scale_bias: float = 0.005  # static relative depth-scale error
    depth_flying_px: int = 3  # flying-pixel band at depth discontinuities, ± pixels
    depth_subpixel_bits: int | None = None  # disparity quantisation bits (None: off)

    def build(self) -> TShapeConfig:
        if self.name != "tshape":
            raise ValueError(f"world.name={self.name!r}: only 'tshape' is simulated here")
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "name"}
        kw["lens_coeffs"] = tuple(self.lens_coeffs)
        return TShapeConfig(**kw)


CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


def world_config(name: str, **overrides) -> TShapeConfig:
    """conf/world/<name>.yaml over ``WorldConf``'s defaults (as the apps read it), with
    ``overrides`` (e.g. ``seed=3``) -> the built ``TShapeConfig``. For scripts outside Hydra."""
    from omegaconf import OmegaConf

    path = CONF_DIR / "world" / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (CONF_DIR / "world").glob("*.yaml"))
        raise ValueError(f"no world config {name!r} in {path.parent} (known: {known})")
    merged = OmegaConf.merge(OmegaConf.structured(WorldConf), OmegaConf.load(path), overrides)
    return WorldConf(**OmegaConf.to_container(merged)).build()


@dataclasses.dataclass
class TrackerConf:
    name: str = "lk"  # temporal tracker: "lk" (pyramidal LK + forward–backward check)


@dataclasses.dataclass
class MatcherConf:
    name: str = "sift"  # re-identification matcher: sift | orb | xfeat | xfeat+lighterglue


@dataclasses.dataclass
class ControllerConf:
    """The controller group (conf/controller/): ``kpservo.control.ControllerConfig``'s fields,
    defaults from ``control.PIXEL_SERVO`` (values and reasons written there only)."""

    kp: float = PIXEL_SERVO.kp  # per-step proportional gain (paper)
    kd: float = PIXEL_SERVO.kd  # per-step derivative gain (paper)
    derivative_alpha: float = PIXEL_SERVO.derivative_alpha  # low-pass on ė, [0, 1)
    u_max: list[float] | None = None  # per-actuator limit (None: no limit)
    tol_t_m: float = PIXEL_SERVO.tol_t_m  # convergence tolerance on the estimated error
    tol_r_deg: float = PIXEL_SERVO.tol_r_deg  # ... and on the rotation error
    hold_steps: int = PIXEL_SERVO.hold_steps  # steps the error must stay inside them
    max_steps: int = PIXEL_SERVO.max_steps  # give up after this many control steps
    run_forever: bool = PIXEL_SERVO.run_forever  # stabilisation mode

    def build(self) -> ControllerConfig:
        kw = dataclasses.asdict(self)
        kw["u_max"] = None if self.u_max is None else tuple(self.u_max)
        return ControllerConfig(**kw)


@dataclasses.dataclass
class EstimatorConf:
    """The pose estimator (``kpservo.pipeline.estimate.PoseEstimatorConfig``: its defaults)."""

    num_hypotheses: int = _EST.num_hypotheses  # RANSAC minimal samples per frame
    threshold_m: float = _EST.threshold_m  # inlier distance on the 3-D residual, m
    min_inliers: int = _EST.min_inliers  # fewer = untrustworthy pose
    refine: str = _EST.refine  # "reprojection" (default), "ray" (3-D GN) or "none" (plain KU)
    depth_sigma_rel: float = _EST.depth_sigma_rel  # "ray": depth σ/z assumed
    pixel_sigma_px: float = _EST.pixel_sigma_px  # keypoint σ assumed by the refinements
    max_refine_deg: float = _EST.max_refine_deg  # "ray": largest turn of a refined pose
    refine_iterations: int = _EST.refine_iterations  # GN / LM steps
    prior_sigma_rel: float = _EST.prior_sigma_rel  # "reprojection": weakest depth prior, σ/z
    cauchy_px: float = _EST.cauchy_px  # "reprojection": Cauchy kernel scale, pixels
    inlier_px: float = _EST.inlier_px  # "reprojection": inlier gate on the pixel residual

    def build(self) -> PoseEstimatorConfig:
        return PoseEstimatorConfig(**dataclasses.asdict(self))


@dataclasses.dataclass
class DepthConf:
    method: str = "median"  # nearest | bilinear | median
    window: int = 5  # median window, pixels (odd)
    edge_threshold: float | None = None  # straddle rejection (fraction of z); None = off

    def build(self) -> DepthSamplingConfig:
        return DepthSamplingConfig(**dataclasses.asdict(self))


@dataclasses.dataclass
class IdentifyConf:
    steps: int = 120  # T, excitation length (paper)
    max_seeds: int = 1000  # keypoints seeded over the whole first image
    min_displacement_px: float = 10.0  # moving-keypoint test (paper)
    ratio_threshold: float = 10.0  # σ_d/σ_{d+1} rank threshold (paper)
    translation_origin: str = "pivot"  # "pivot" (default) or "raw" (paper's KU translation)
    robust_fit: bool = False  # Huber fit of M
    still_frames: int = _IDENT.still_frames  # frames of the still body averaged into I_0
    # re-measurements of the reference depth through the poses (0 for a camera whose depth
    # error has no static part, e.g. world=tshape_correlated)
    reference_passes: int = _IDENT.reference_passes
    save: str | None = "identification.npz"  # where to save (relative to the run dir)


@dataclasses.dataclass
class AppConf:
    """Top level of identify.py / servo.py."""

    world: WorldConf = field(default_factory=WorldConf)
    tracker: TrackerConf = field(default_factory=TrackerConf)
    matcher: MatcherConf = field(default_factory=MatcherConf)
    controller: ControllerConf = field(default_factory=ControllerConf)
    estimator: EstimatorConf = field(default_factory=EstimatorConf)
    depth: DepthConf = field(default_factory=DepthConf)
    identify: IdentifyConf = field(default_factory=IdentifyConf)
    identification: str | None = None  # servo.py: reuse a saved identification (.npz)
    q_filter_alpha: float = 0.0  # temporal smoothing of the measured q, [0, 1)
    gt_baseline: bool = True  # also run the ground-truth-pose controller (paper Fig. 5)
    rerun: bool = True  # write a rerun recording (run.rrd)
    rerun_image_every: int = 2  # log every n-th image into the recording
    progress: bool = True  # progress bars


def register() -> None:
    """Register the schema and the group defaults in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="app_schema", node=AppConf)
    cs.store(group="world", name="schema_tshape", node=WorldConf)
    cs.store(group="tracker", name="schema", node=TrackerConf)
    cs.store(group="matcher", name="schema", node=MatcherConf)
    cs.store(group="controller", name="schema", node=ControllerConf)


def build(cfg) -> dict:
    """OmegaConf config -> the pipeline's validated frozen configs (raises ValueError)."""
    from omegaconf import OmegaConf

    c: AppConf = OmegaConf.to_object(cfg)
    # Hydra refuses a typo'd key, but a "+key=value" override adds one that nothing reads.
    unknown = unknown_keys(cfg, c)
    if unknown:
        raise ValueError(f"unknown config keys {unknown} (see AppConf for the fields)")
    check_finite(c)
    if c.identify.steps < 3:
        raise ValueError(f"identify.steps must be >= 3 (identification needs 3 commands), "
                         f"got {c.identify.steps}")  # fmt: skip
    if c.rerun_image_every < 1:
        raise ValueError(f"rerun_image_every must be >= 1, got {c.rerun_image_every}")
    est = c.estimator.build()
    depth = c.depth.build()
    world = c.world.build()
    ident = IdentificationConfig(
        tracker=c.tracker.name,
        max_seeds=c.identify.max_seeds,
        min_displacement_px=c.identify.min_displacement_px,
        depth=depth,
        estimator=est,
        ratio_threshold=c.identify.ratio_threshold,
        translation_origin=c.identify.translation_origin,
        robust_fit=c.identify.robust_fit,
        still_frames=c.identify.still_frames,
        reference_passes=c.identify.reference_passes,
        seed=c.world.seed,
    )
    servo = ServoConfig(
        matcher=c.matcher.name,
        tracker=c.tracker.name,
        depth=depth,
        estimator=est,
        controller=c.controller.build(),
        q_filter_alpha=c.q_filter_alpha,
        seed=c.world.seed,
    )
    explore = ExploreConfig(steps=c.identify.steps, dt_s=world.dt_s)
    return {"app": c, "world": world, "ident": ident, "servo": servo, "explore": explore,
            "scene": SceneConfig()}  # fmt: skip
