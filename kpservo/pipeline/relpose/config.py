"""The relative-pose app's settings (``experiments/relative_pose.py``, ``conf/relative_pose.yaml``).

Dataclasses registered in Hydra's ConfigStore (``register``), so a typo or a wrong type fails at
start-up. Defaults were picked by measurement on all three redkitchen windows (see
docs/architecture.md, "Relative pose on real frames").
"""

from __future__ import annotations

import dataclasses

from omegaconf import MISSING

from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M

SCHEMA_NAME = "relative_pose_schema"


@dataclasses.dataclass
class MatcherConf:
    name: str = "xfeat"  # sift | orb | xfeat | xfeat+lighterglue
    ratio: float = 0.85  # Lowe's ratio (sift, orb); paper: 0.85
    mutual: bool = False  # sift: also require mutual nearest neighbours
    max_features: int = 0  # sift/orb feature cap (0 = all for SIFT)
    top_k: int = 2048  # xfeat keypoints per image


@dataclasses.dataclass
class DepthConf:
    method: str = "nearest"  # nearest | bilinear | median (on the registered depth)
    window: int = 5  # median window, pixels (odd)
    edge_threshold: float | None = 0.03  # straddle rejection, relative depth spread; null = off
    min_depth: float = 0.3  # metres; readings outside [min, max] are invalid
    max_depth: float = 4.0


@dataclasses.dataclass
class RegistrationConf:
    mode: str = "auto"  # auto (fit to this sequence's edges) | none | manual
    scale: float = 1.0  # manual: f_colour / f_depth
    du: float = 0.0  # manual: pixels
    dv: float = 0.0
    bx: float = 0.0  # manual: the colour camera's centre in the depth camera's frame, metres
    by: float = 0.0
    baseline: bool = False  # auto: also fit (bx, by), the parallax a similarity leaves out
    num_frames: int = 5  # auto: frames (evenly spread over the window) used for the fit
    min_gain_px: float = 0.5  # auto: keep the fit only if it lowers the edge cost by this (px)
    min_gain_rel: float = 0.1  # auto: ... and by this fraction of the identity's cost


@dataclasses.dataclass
class RansacConf:
    num_hypotheses: int = 512  # 3-point samples per frame
    threshold_m: float = DEFAULT_THRESHOLD_M  # inlier distance, metres (geometry.ransac)
    lo_iterations: int = 2  # local-optimisation refits
    min_inliers: int = 6  # below: the frame has no pose
    seed: int = 0  # JAX PRNG seed (frame k uses fold_in(seed, k))


@dataclasses.dataclass
class RefineConf:
    enabled: bool = True  # ray-aware Gauss–Newton on the RANSAC inliers
    sigma_px: float = 1.0  # keypoint noise across the ray, pixels
    depth_k: float = 0.003  # depth noise along the ray: sigma_z = depth_k * z^2 (Kinect-like)
    iterations: int = 5
    huber: float = 2.0  # Huber threshold on the Mahalanobis residual


@dataclasses.dataclass
class ReprojectionConf:
    # kpservo.geometry.reprojection.estimate_pose_reprojection: reference 3D points of frame s,
    # keypoints of frame k, frame k's depth at them as a weak prior.
    sigma_px: float = 0.5  # keypoint noise, pixels
    prior_sigma_rel: float = 0.0015  # σ/z of frame k's depth as a prior (strong: see docs)
    # > 0: each match's prior σ grows with its image shift between the two frames,
    # prior_sigma_rel · (1 + |Δuv| / prior_shift_px) (a depth error that varies over the image
    # cancels only for points that stay put); 0 = one σ for every match
    prior_shift_px: float = 0.0
    # > 0: the depth prior's weight is measured on each frame: after the first fit, σ/z of the
    # last fit is max(prior_sigma_rel, prior_adapt · 1.4826 · median of the relative depth
    # residuals at the inliers) (geometry.depth_prior), so a frame whose depth disagrees with
    # its pixels gets a weaker prior and a consistent one keeps the strong one; 0 = off
    prior_adapt: float = 0.0
    prior_adapt_center: str = "abs"  # abs (about zero: a bias counts) | mad (about the median)
    # > 0: the residuals above at a pose refitted with this σ/z (the pixels' pose); 0 = at the
    # first fit's pose
    prior_probe_rel: float = 0.0
    # per-frame depth correction fitted to the same residuals before the last fit:
    # none | scale (z(1+s)) | affine (z(1 + s + a x_n + b y_n): a small depth-to-colour turn)
    depth_model: str = "none"
    cauchy_px: float = 2.0  # scale of the Cauchy kernel on the pixel residual, pixels
    inlier_px: float = 3.0  # reprojection residual below which a match is an inlier, pixels
    iterations: int = 8  # Levenberg–Marquardt steps of each fit
    use_prev: bool = True  # start also from the previous frame's pose (direct pairs)


@dataclasses.dataclass
class Open3DConf:
    # Open3D's hybrid (photometric + depth) RGB-D odometry between the same pairs (frame 0,
    # frame k) as the other estimators: a second, dense anchor beside the plain baseline. Runs
    # only where the optional `bench` extra (open3d) is installed; metrics.json says when not.
    enabled: bool = True  # run it when open3d can be imported
    # false: colour and depth as the folder gives them (as the plain baseline takes them);
    # true: the depth registered to colour as ours is (the registration's colour intrinsics)
    registered: bool = False
    init_from_previous: bool = True  # start frame k from frame k-1's result (else identity)
    # largest depth difference of a correspondence, metres (Open3D's default); the depth
    # range is depth.min_depth .. depth.max_depth
    depth_diff_max: float = 0.03
    # Gauss-Newton steps per pyramid level, in Open3D's order (its default)
    iterations: list[int] = dataclasses.field(default_factory=lambda: [20, 10, 5])


@dataclasses.dataclass
class RelativePoseConf:
    data_dir: str = MISSING  # folder in the 7-Scenes / tsdf-fusion layout
    depth_scale: float = 1e-3  # metres per raw depth unit (7-Scenes: millimetres)
    first: int | None = None  # first frame number to use (inclusive; null = from the start)
    last: int | None = None  # last frame number (inclusive; null = to the end)
    stride: int = 1  # use every stride-th frame
    # the folder's lens (camera-distortion.txt), for ours and the baseline alike: keypoints
    # undistorted before back-projection and the pixel fit; false = raw keypoints as pinhole
    lens: bool = True
    mode: str = "auto"  # direct (to frame 0) | chain (to the previous frame) | auto
    chain_min_inliers: int = 30  # auto: fewer direct inliers than this -> chain instead
    estimator: str = "reprojection"  # reprojection (2D-3D fit) | ku (RANSAC-KU + refine below)
    matcher: MatcherConf = dataclasses.field(default_factory=MatcherConf)
    depth: DepthConf = dataclasses.field(default_factory=DepthConf)
    registration: RegistrationConf = dataclasses.field(default_factory=RegistrationConf)
    ransac: RansacConf = dataclasses.field(default_factory=RansacConf)
    refine: RefineConf = dataclasses.field(default_factory=RefineConf)
    reprojection: ReprojectionConf = dataclasses.field(default_factory=ReprojectionConf)
    baseline: bool = True  # also run the plain SIFT baseline on the same frames
    open3d: Open3DConf = dataclasses.field(default_factory=Open3DConf)
    plot: bool = True  # write errors.png


def register() -> None:
    """Register the schema (``relative_pose_schema``) in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=RelativePoseConf)
