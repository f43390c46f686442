"""The controller's settings and their defaults, written once: every path reads them here.

``ControllerConfig`` is the one settings type of the decoupled PD (plain values;
``make_pd_controller`` turns them into the jitted parameters). Its defaults are the paper's
gains and the pixel-level T-shape loop's settings (what the apps and ``pipeline.servo`` use);
the batch engine and the RVR+ 1-DoF servo start from the presets below, and each difference
from the defaults carries its reason. The Hydra schema
(pipeline.appconfig), the pixel-level servo (pipeline.servo), the RVR+ 1-DoF servo
(pipeline.rvr.axis), the batch engine (batch.params) and scripts/rvr_run.py all take their
controller defaults from this module.
"""

from __future__ import annotations

import dataclasses
import math

PAPER_KP = 0.2  # per-step proportional gain, paper Section III-A
PAPER_KD = 0.3  # per-step derivative gain, paper Section III-A


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Decoupled PD in configuration space, u = M⁻¹(Kp e + Kd ė)/dt (per-step gains).

    Defaults: the T-shape pixel loop (``pipeline.servo``, the apps' ``controller`` group). It
    stops on the ESTIMATED error, whose per-frame noise from tracking and RANSAC-KU is about
    1 mm / 0.2°: 3 mm / 0.5° leaves that as margin inside the 5 mm / 1° true-error acceptance.

    Attributes:
        kp, kd: per-step gains on every configuration entry (dimensionless; see control.pd).
        derivative_alpha: low-pass coefficient of ė in [0, 1) (0 = raw difference). 0.5 filters
            the derivative of the estimate's noise; it was set when the pixel loop was tuned on
            the default scene, and the README's pixel-level figures (31 steps, 0.85 mm / 0.22°)
            rest on it.
        u_max: per-actuator limit (absolute, actuator units) or None for none.
        tol_t_m, tol_r_deg: convergence tolerances on the error the loop sees (metres, degrees).
        hold_steps: the error must stay inside the tolerances this many steps.
        max_steps: give up after this many control steps (30 s at 10 Hz).
        run_forever: stabilisation mode: never stop on convergence (until max_steps).
    """

    kp: float = PAPER_KP
    kd: float = PAPER_KD
    derivative_alpha: float = 0.5
    u_max: tuple[float, ...] | None = None
    tol_t_m: float = 0.003
    tol_r_deg: float = 0.5
    hold_steps: int = 5
    max_steps: int = 300
    run_forever: bool = False

    def __post_init__(self) -> None:
        if not (self.kp >= 0 and self.kd >= 0):  # "not >=" also refuses NaN
            raise ValueError(f"gains must be non-negative, got kp={self.kp}, kd={self.kd}")
        if self.kp == 0:
            raise ValueError("kp must be positive: with kp = 0 the loop never moves")
        if not (math.isfinite(self.kp) and math.isfinite(self.kd)):
            raise ValueError(f"gains must be finite, got kp={self.kp}, kd={self.kd}")
        if not 0 <= self.derivative_alpha < 1:
            raise ValueError(f"derivative_alpha must lie in [0, 1), got {self.derivative_alpha}")
        if self.u_max is not None and any(not (v > 0 and math.isfinite(v)) for v in self.u_max):
            raise ValueError(f"u_max entries must be positive, got {self.u_max}")
        if not (self.tol_t_m > 0 and self.tol_r_deg > 0):
            raise ValueError("tolerances must be positive")
        if self.hold_steps < 1 or self.max_steps < 1:
            raise ValueError("hold_steps and max_steps must be >= 1")


# The T-shape pixel loop: the defaults.
PIXEL_SERVO = ControllerConfig()

# The batch engine (and ``make_pd_controller``'s defaults): it measures the TRUE body error, so
# it stops on the 5 mm / 1° acceptance itself; 0.3 removes the alternating closed-loop mode of
# the paper's gains (poles 0.855, 0.035, 0 on the kinematic plant; control.pd).
BATCH_SERVO = ControllerConfig(derivative_alpha=0.3, tol_t_m=0.005, tol_r_deg=1.0)

# The RVR+ 1-DoF servo (pipeline.rvr.axis): the pixel loop's estimated-error tolerances; the ė
# low-pass of the batch loop; one scalar with its own gain settles without overshoot at the
# paper's gains, so 3 in-tolerance steps confirm it, and 200 steps (20 s at 10 Hz) bound a
# drive across the view.
AXIS_SERVO = ControllerConfig(derivative_alpha=0.3, hold_steps=3, max_steps=200)
