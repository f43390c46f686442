"""Structured config of ``experiments/servo_chain.py`` (the chain worlds at keypoint level).

Registered in Hydra's ConfigStore like ``pipeline.appconfig``: a typo, a wrong type or an
unknown key fails at start-up; ``build`` adds the range checks by building the pipeline's own
frozen configs (``ChainRunConfig``, ``ChainServoConfig``), which raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

from kpservo.confcheck import check_finite, unknown_keys
from kpservo.control.chain_servo import ChainServoConfig
from kpservo.pipeline.chain_run import WORLDS, ChainRunConfig

_SERVO = ChainServoConfig()
_RUN = ChainRunConfig()


@dataclasses.dataclass
class ChainWorldConf:
    """A chain world (``pipeline.chain_run.WORLDS``; ``kpservo.sim.chain`` for each)."""

    name: str = "arm_rrr"  # "arm_rrr", "arm_rpr" or "random"
    seed: int = 0  # excitation, keypoints, noise, start/goal; "random": the chain too


@dataclasses.dataclass
class ChainObserveConf:
    """The keypoint observation model (``sim.chain_tracks``)."""

    num_frames: int = _RUN.num_frames  # identification frames
    depth_sigma_rel: float = _RUN.depth_sigma_rel  # depth noise σ/z along the ray
    pixel_sigma: float = _RUN.pixel_sigma  # image noise, px
    goal_frames: int = _RUN.goal_frames  # still goal frames averaged


@dataclasses.dataclass
class ChainControllerConf:
    """The stacked-q decoupled PD (``control.chain_servo.ChainServoConfig``)."""

    kp: float = _SERVO.kp
    kd: float = _SERVO.kd
    max_steps: int = _SERVO.max_steps
    u_max: float | None = _SERVO.u_max  # per-input limit (rad/s or m/s)


@dataclasses.dataclass
class ChainAppConf:
    world: ChainWorldConf = field(default_factory=ChainWorldConf)
    observe: ChainObserveConf = field(default_factory=ChainObserveConf)
    controller: ChainControllerConf = field(default_factory=ChainControllerConf)
    truth_model: bool = True  # also servo with the true model (separates identification)
    oracle: bool = True  # also servo on the true joint values (steps baseline)
    rerun: bool = True  # write run.rrd
    progress: bool = True  # progress bar over the stages


def register() -> None:
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="chain_app_schema", node=ChainAppConf)


def build(cfg) -> dict:
    """OmegaConf config -> {"app", "world" (ChainConfig), "run", "servo"} (raises ValueError)."""
    from omegaconf import OmegaConf

    c: ChainAppConf = OmegaConf.to_object(cfg)
    unknown = unknown_keys(cfg, c)
    if unknown:
        raise ValueError(f"unknown config keys {unknown} (see ChainAppConf for the fields)")
    check_finite(c)
    if c.world.name not in WORLDS:
        raise ValueError(f"world.name={c.world.name!r}: chain worlds are {sorted(WORLDS)}")
    world = WORLDS[c.world.name](c.world.seed)
    o = c.observe
    servos = ("keypoints",) + ("truth_model",) * c.truth_model + ("oracle",) * c.oracle
    run = ChainRunConfig(
        num_frames=o.num_frames, depth_sigma_rel=o.depth_sigma_rel, pixel_sigma=o.pixel_sigma,
        goal_frames=o.goal_frames, servos=servos,
    )  # fmt: skip
    servo = dataclasses.replace(
        _SERVO, kp=c.controller.kp, kd=c.controller.kd, max_steps=c.controller.max_steps,
        u_max=c.controller.u_max, depth_sigma_rel=o.depth_sigma_rel, pixel_sigma=o.pixel_sigma,
        focal_px=world.intrinsics().fx,
    )  # fmt: skip
    return {"app": c, "world": world, "run": run, "servo": servo}
