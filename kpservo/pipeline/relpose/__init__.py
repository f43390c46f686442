"""Relative pose of every frame of a real RGB-D window w.r.t. its first frame, scored against
the window's reference poses (the shell of ``experiments/relative_pose.py``). One concern a
module:

- ``config``: the app's settings (Hydra structured configs; ``register``).
- ``fit``: one pose fit between two frames' keypoints (padded RANSAC-Kabsch, the 2D-3D
  reprojection fit, the ray-aware refinement).
- ``estimator``: ``Estimator`` (match, sample depth, fit; direct, chained or both per frame),
  ours (``make_estimator``, with the depth registration) and the plain SIFT baseline.
- ``open3d_odometry``: Open3D's hybrid RGB-D odometry on the same pairs (optional dependency).
- ``metrics``: pose errors, summaries, ratios and the lever-arm diagnostic.
- ``report``: per_frame.csv, errors.png, metrics.json, the printed table.
- ``experiment``: one window end to end (``load_window``, ``run_experiment``).
"""

from kpservo.pipeline.relpose.config import (
    DepthConf,
    MatcherConf,
    Open3DConf,
    RansacConf,
    RefineConf,
    RegistrationConf,
    RelativePoseConf,
    ReprojectionConf,
    register,
)
from kpservo.pipeline.relpose.estimator import (
    Estimator,
    baseline_estimator,
    colour_to_depth_motion,
    fit_registration,
    make_estimator,
)
from kpservo.pipeline.relpose.experiment import load_window, run_experiment
from kpservo.pipeline.relpose.fit import (
    fit_pose,
    fit_pose_reprojection,
    point_covariance,
    refine_pose_ray,
)
from kpservo.pipeline.relpose.metrics import (
    evaluate,
    lever_arm,
    median_ratios,
    pose_errors,
    summary,
)
from kpservo.pipeline.relpose.open3d_odometry import Open3DOdometry, import_open3d
from kpservo.pipeline.relpose.report import format_table

__all__ = [
    "DepthConf",
    "Estimator",
    "MatcherConf",
    "Open3DConf",
    "Open3DOdometry",
    "RansacConf",
    "RefineConf",
    "RegistrationConf",
    "RelativePoseConf",
    "ReprojectionConf",
    "baseline_estimator",
    "colour_to_depth_motion",
    "evaluate",
    "fit_pose",
    "fit_pose_reprojection",
    "fit_registration",
    "format_table",
    "import_open3d",
    "lever_arm",
    "load_window",
    "make_estimator",
    "median_ratios",
    "point_covariance",
    "pose_errors",
    "refine_pose_ray",
    "register",
    "run_experiment",
    "summary",
]
