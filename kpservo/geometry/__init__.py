"""Pure-JAX rigid geometry: SO(3), poses, Kabsch–Umeyama and RANSAC (one instance per call)."""

from kpservo.geometry import so3
from kpservo.geometry.se3 import Pose

__all__ = ["so3", "Pose"]

try:  # filled in as the modules land; keep the package importable meanwhile
    from kpservo.geometry.kabsch import KabschResult, kabsch_umeyama  # noqa: F401
    from kpservo.geometry.ransac import RansacResult, ransac_kabsch  # noqa: F401

    __all__ += ["KabschResult", "kabsch_umeyama", "RansacResult", "ransac_kabsch"]
except ImportError:  # pragma: no cover
    pass
