"""Identification stage (paper Section II-A): excite, record, track, pose, configuration space, M.

Runs on any ``RGBDSource`` + ``Actuator`` pair (the simulated T-shape, the RVR+ twin, a replayed
recording, the real robot): the method never learns where its correspondences come from.

Split by concern; every name importable from ``kpservo.pipeline.identification`` before the
split still is:

- ``config``: ``DepthSamplingConfig``, ``IdentificationConfig`` (settings, refused at start-up).
- ``store``: ``Identification`` (the result) and its versioned ``.npz`` (``FORMAT``, ``VERSION``).
- ``reference``: I_0 and its points: ``record_excitation``, ``average_still_frames``,
  ``refine_reference_points``.
- ``masks``: the body's regions in I_0: ``silhouette_interior``, ``grid_seeds``,
  ``hull_body_mask``.
- ``stage``: ``identify_from_frames`` (frames -> Identification), ``run_identification``.
"""

from kpservo.pipeline.identification.config import DepthSamplingConfig, IdentificationConfig
from kpservo.pipeline.identification.masks import grid_seeds, hull_body_mask, silhouette_interior
from kpservo.pipeline.identification.reference import (
    average_still_frames,
    record_excitation,
    refine_reference_points,
)
from kpservo.pipeline.identification.stage import identify_from_frames, run_identification
from kpservo.pipeline.identification.store import FORMAT, VERSION, Identification

__all__ = [
    "FORMAT",
    "VERSION",
    "DepthSamplingConfig",
    "Identification",
    "IdentificationConfig",
    "average_still_frames",
    "grid_seeds",
    "hull_body_mask",
    "identify_from_frames",
    "record_excitation",
    "refine_reference_points",
    "run_identification",
    "silhouette_interior",
]
