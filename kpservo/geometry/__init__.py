"""Pure-JAX rigid geometry: SO(3), poses, Kabsch–Umeyama and RANSAC (one instance per call)."""

from kpservo.geometry import so3
from kpservo.geometry.kabsch import KabschResult, kabsch_umeyama
from kpservo.geometry.ransac import RansacResult, ransac_kabsch
from kpservo.geometry.se3 import Pose

__all__ = ["so3", "Pose", "KabschResult", "kabsch_umeyama", "RansacResult", "ransac_kabsch"]

try:  # ray-aware refinement lands after the core
    from kpservo.geometry.refine import RayNoise, refine_pose_ray_aware  # noqa: F401

    __all__ += ["RayNoise", "refine_pose_ray_aware"]
except ImportError:  # pragma: no cover
    pass
