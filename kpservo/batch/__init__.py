"""Batched closed loops on MJX: vmapped identification and servo rollouts, sharded over devices.

See ``kpservo.batch.rollout``: ``make_engine(EngineConfig(...)) -> Engine`` with ``identify``,
``servo``, ``run`` (and ``identify_oracle``, ``servo_init``/``advance``/``finish`` for the
benchmark path); ``make_params`` builds the traced ``SweepParams``.
"""

from kpservo.batch.rollout import (
    Engine,
    EngineConfig,
    IdentResult,
    ServoCarry,
    ServoMetrics,
    ServoProblem,
    SweepParams,
    make_engine,
    make_params,
    metrics_dict,
)

__all__ = [
    "Engine",
    "EngineConfig",
    "IdentResult",
    "ServoCarry",
    "ServoMetrics",
    "ServoProblem",
    "SweepParams",
    "make_engine",
    "make_params",
    "metrics_dict",
]
