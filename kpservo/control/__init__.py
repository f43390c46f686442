"""Decoupled PD control in configuration space (pure JAX; paper Section II-B)."""

from kpservo.control.pd import (
    PDController,
    PDInfo,
    PDState,
    make_pd_controller,
    pd_init,
    pd_restart,
    pd_step,
)
from kpservo.control.settings import AXIS_SERVO, BATCH_SERVO, PIXEL_SERVO, ControllerConfig

__all__ = [
    "AXIS_SERVO",
    "BATCH_SERVO",
    "PIXEL_SERVO",
    "ControllerConfig",
    "PDController",
    "PDInfo",
    "PDState",
    "make_pd_controller",
    "pd_init",
    "pd_restart",
    "pd_step",
]
