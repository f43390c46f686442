"""Decoupled PD control in configuration space (pure JAX; paper Section II-B)."""

from kpservo.control.pd import (
    DEFAULT_KD,
    DEFAULT_KP,
    PDController,
    PDInfo,
    PDState,
    make_pd_controller,
    pd_init,
    pd_restart,
    pd_step,
)

__all__ = [
    "DEFAULT_KD",
    "DEFAULT_KP",
    "PDController",
    "PDInfo",
    "PDState",
    "make_pd_controller",
    "pd_init",
    "pd_restart",
    "pd_step",
]
