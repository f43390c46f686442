"""Sensor and actuator protocols: the seam between the method and the world.

The simulated T-shape, the RVR+ twin, a replayed recording and the real OAK-D/RVR+ all
implement these, so ``pipeline.identification`` and ``pipeline.servo`` run unchanged on each.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from kpservo.rgbd import Intrinsics, RGBDFrame

__all__ = ["Actuator", "RGBDSource"]


@runtime_checkable
class RGBDSource(Protocol):
    """Anything that yields aligned RGB-D frames."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    def capture(self) -> RGBDFrame:
        """Return the newest frame (blocking until one is available).

        Raises ``SourceTimeout`` when none came in time, another exception when the source
        failed for good. ``frame.timestamp`` is on the source's clock (capture time)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Actuator(Protocol):
    """Anything driven by velocity commands.

    ``u`` is the command vector in the actuator's own frame F (its size is ``num_inputs``):
    joint velocities for the T-shape, (linear m/s, angular rad/s) for the RVR+.
    """

    @property
    def num_inputs(self) -> int: ...

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Apply ``u`` for ``dt`` seconds (a simulator advances its clock; hardware sends the
        command and returns at once, the caller paces the loop)."""
        ...

    def stop(self) -> None:
        """Command zero velocity. Must be safe to call at any time, repeatedly."""
        ...
