"""The Sphero RVR+ on the generic pipeline (paper Section III-B, and beyond it).

The RVR+ is nonholonomic and underactuated (u = [v m/s, ω rad/s] drives three planar DoF), so
the square-M decoupled PD of ``pipeline.servo`` does not apply. What this package adds, one
concern a module:

- ``excitation``: the paper's sequences, straight at constant v (T = 16) and turn in place at
  constant ω, slightly more than one turn (T = 36); the DoF and input names.
- ``identify``: ``identify_rvr`` (the generic identification plus the wrapped-angle and pivot
  fixes) and ``AxisModel``, the 1-DoF model it yields.
- ``tracking``: ``Reidentifier`` (matching against I_0) and ``PoseTracker`` (match, then track).
- ``axis``: the 1-DoF servo (``AxisServo``), a policy of the one servo loop (``pipeline.loop``).
- ``planar``: a planar goal by turn–drive–turn (``PlanarServo``), each leg a loop policy.
- ``sequences``: sequences as recording folders, and the twin's set for ``source=sim``.
- ``analysis``: per method (XFeat+RotRef, LK, SIFT) the Table I/II figures of one sequence.

The run script's machinery (settings, devices, modes; ``scripts/rvr_run.py`` keeps its command
line) is the subpackage ``run``, imported on its own; its safety layer (``SafeActuator``,
``EStop``) lives in ``kpservo.hardware.safety``.
"""

from kpservo.pipeline.rvr.analysis import (
    METHODS,
    AnalysisConfig,
    MethodAnalysis,
    analyse_sequence,
    correspondences,
)
from kpservo.pipeline.rvr.axis import AxisServo, AxisServoConfig, scalar_config
from kpservo.pipeline.rvr.excitation import (
    INPUT_OF_DOF,
    KINDS,
    SLOT_OF_DOF,
    ExcitationConfig,
    infer_kind,
)
from kpservo.pipeline.rvr.identify import AxisModel, RVRIdentifyConfig, identify_rvr
from kpservo.pipeline.rvr.planar import (
    PlanarModel,
    PlanarServo,
    PlanarServoConfig,
    Segment,
    plan_turn_drive_turn,
)
from kpservo.pipeline.rvr.sequences import (
    SimSequencesConfig,
    load_sequence,
    make_sim_sequences,
    record_sequence_folder,
)
from kpservo.pipeline.rvr.tracking import REID_METHODS, PoseTracker, Reidentifier, TrackingConfig

__all__ = [
    "INPUT_OF_DOF",
    "KINDS",
    "METHODS",
    "REID_METHODS",
    "SLOT_OF_DOF",
    "AnalysisConfig",
    "AxisModel",
    "AxisServo",
    "AxisServoConfig",
    "ExcitationConfig",
    "MethodAnalysis",
    "PlanarModel",
    "PlanarServo",
    "PlanarServoConfig",
    "PoseTracker",
    "RVRIdentifyConfig",
    "Reidentifier",
    "Segment",
    "SimSequencesConfig",
    "TrackingConfig",
    "analyse_sequence",
    "correspondences",
    "identify_rvr",
    "infer_kind",
    "load_sequence",
    "make_sim_sequences",
    "plan_turn_drive_turn",
    "record_sequence_folder",
    "scalar_config",
]
