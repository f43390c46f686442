"""Batched closed loops on MJX: vmapped identification and servo rollouts, sharded over devices.

- ``kpservo.batch.params``: ``EngineConfig`` (static), ``SweepParams`` / ``make_params``
  (traced);
- ``kpservo.batch.state``: the per-world state and results ``IdentResult``,
  ``ServoProblem``, ``ServoCarry``, ``ServoMetrics``, and ``metrics_dict``;
- ``kpservo.batch.kernels``: one world's rollouts (``WorldKernels``: identify, servo_init,
  servo_step, advance, finish), pure and vmappable;
- ``kpservo.batch.engine``: ``make_engine(EngineConfig(...)) -> Engine`` with ``identify``,
  ``servo``, ``run`` (and ``identify_oracle``, ``servo_init``/``advance``/``finish`` for the
  benchmark path): the kernels vmapped, jitted and sharded;
- ``kpservo.batch.ablation``: sweeps over the engine (Hydra app ``experiments/ablate.py``).
"""

from kpservo.batch.engine import Engine, make_engine
from kpservo.batch.kernels import WorldKernels
from kpservo.batch.params import EngineConfig, SweepParams, make_params
from kpservo.batch.state import IdentResult, ServoCarry, ServoMetrics, ServoProblem, metrics_dict

__all__ = [
    "Engine",
    "EngineConfig",
    "IdentResult",
    "ServoCarry",
    "ServoMetrics",
    "ServoProblem",
    "SweepParams",
    "WorldKernels",
    "make_engine",
    "make_params",
    "metrics_dict",
]
