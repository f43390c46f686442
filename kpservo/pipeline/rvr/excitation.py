"""The RVR's excitation sequences and the names of its two DoF and two inputs.

The RVR+ command is ``u = [v m/s, ω rad/s]`` (``INPUT_OF_DOF``); a discovered DoF sits in the
first slot of q_t or q_r of the (6,) configuration layout (``SLOT_OF_DOF``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kpservo.geometry.se2 import CMD_OMEGA, CMD_V
from kpservo.identify import ROT_SLOTS, TRANS_SLOTS

KINDS = ("translation", "rotation")
INPUT_OF_DOF = {"translation": CMD_V, "rotation": CMD_OMEGA}  # u = [v, ω] (geometry.se2)
# First entry of q_t / q_r in the (6,) layout (identify.TRANS_SLOTS / ROT_SLOTS).
SLOT_OF_DOF = {"translation": TRANS_SLOTS.start, "rotation": ROT_SLOTS.start}


# ---- excitation ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExcitationConfig:
    """The paper's single-DoF sequences (Section III-B); constant commands.

    Attributes:
        kind: "translation" (straight) or "rotation" (turn in place).
        steps: T; None = the paper's 16 (translation) / 36 (rotation).
        linear_m_s: forward speed of a translation sequence, m/s. 0.3 m/s (48 cm over T = 16 at
            10 Hz) keeps the body's image motion at ~15 px/frame, which pyramidal LK follows on
            the twin's texture; 0.47 m/s (the paper's ~75 cm) loses most tracks by mid-way.
        turns: full turns commanded over a rotation sequence ("slightly more than one").
        dt_s: control interval, seconds (10 fps camera).
        reverse: drive backwards / turn clockwise.
    """

    kind: str = "translation"
    steps: int | None = None
    linear_m_s: float = 0.3
    turns: float = 1.05
    dt_s: float = 0.1
    reverse: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.steps is not None and self.steps < 3:
            raise ValueError(f"steps must be >= 3 (identification needs 3), got {self.steps}")
        if not (self.dt_s > 0 and self.linear_m_s > 0 and self.turns > 0):
            raise ValueError("dt_s, linear_m_s and turns must be positive")

    @property
    def num_steps(self) -> int:
        return self.steps if self.steps is not None else (16 if self.kind == "translation" else 36)

    def commands(self) -> np.ndarray:
        """(T, 2) constant commands [v m/s, ω rad/s]."""
        T = self.num_steps
        sign = -1.0 if self.reverse else 1.0
        if self.kind == "translation":
            u = np.array([sign * self.linear_m_s, 0.0])
        else:
            u = np.array([0.0, sign * 2 * np.pi * self.turns / (T * self.dt_s)])
        return np.tile(u, (T, 1))


def infer_kind(commands: np.ndarray) -> str:
    """(T, 2) commands -> the kind whose input dominates ("translation" if |v| ≥ 0.1 m/s·|ω|
    in RMS: 0.1 m is roughly the RVR's half-length, the lever that makes the two comparable)."""
    c = np.asarray(commands, np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] == 0:
        raise ValueError(f"commands must be (T, 2) [v, ω], got {c.shape}")
    rms = np.sqrt(np.mean(c**2, axis=0))
    if not np.any(rms > 0):
        raise ValueError("all commands are zero: neither a translation nor a rotation sequence")
    return "translation" if rms[0] >= 0.1 * rms[1] else "rotation"
