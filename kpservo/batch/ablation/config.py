"""Ablation config: the Hydra schema (AblateConf), the job's cells, its EngineConfig, and
the tracker profile each cell runs with (conf/profile/<name>.yaml in ``profile_dir``)."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import field
from pathlib import Path
from typing import Any

from kpservo.batch.distributed import DistributedConf
from kpservo.batch.params import EngineConfig
from kpservo.confcheck import check_finite, unknown_keys
from kpservo.control.settings import PAPER_KD, PAPER_KP
from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M

_E = EngineConfig()  # the engine's defaults: EngineConf below reads them, never repeats them

TRACED_AXES = (
    "profile",
    "pixel_noise_scale",
    "pixel_sigma_px",
    "depth_sigma_rel",
    "outlier_rate",
    "dropout_rate",
    "gains",
    "ransac_threshold_m",
)
STATIC_AXES = ("tilt_deg", "num_keypoints", "num_hypotheses")
# Noise-like axes, in the order the noise plot looks for the one that varies.
NOISE_AXES = ("pixel_sigma_px", "pixel_noise_scale", "depth_sigma_rel", "outlier_rate",
              "dropout_rate")  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Structured config (Hydra schema: typos and wrong types fail at start-up)
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class WorldConf:
    """The simulated T-shape every world shares (kpservo.sim.tshape.TShapeConfig)."""

    fovy_deg: float = 35.0  # vertical field of view, degrees (the pipeline's)
    slide_range_m: float = 0.08  # slides limited to ±this, metres
    hinge_range_deg: float = 120.0  # hinge limited to ±this, degrees
    max_tilt_deg: float = 30.0  # plane tilt drawn per world in [0, this] (when tilt_deg is None)
    dt_s: float = 0.1  # control interval, seconds
    substeps: int = 10  # physics steps per control interval


@dataclasses.dataclass
class EngineConf:
    """kpservo.batch.EngineConfig's knobs (static: one compile per distinct value)."""

    num_keypoints: int = _E.num_keypoints  # N body keypoints per world
    num_hypotheses: int = _E.num_hypotheses  # H RANSAC hypotheses per pose
    ident_steps: int = _E.ident_steps  # T, excitation steps (paper)
    servo_steps: int = _E.servo_steps  # servo steps before giving up
    ransac_min_inliers: int = _E.ransac_min_inliers  # fewer final inliers -> pose not ok
    ident_init_fraction: float = _E.ident_init_fraction  # reference pose within this fraction
    servo_range_fraction: float = _E.servo_range_fraction  # start/goal within this fraction
    tol_t_m: float = _E.tol_t_m  # success: true final translation error, metres
    tol_r_deg: float = _E.tol_r_deg  # success: true final rotation error, degrees
    hold_steps: int = _E.hold_steps  # PD: in-tolerance steps before it stops
    derivative_alpha: float = _E.derivative_alpha  # PD derivative low-pass
    # program layout, same results (docs/engine_speed.md): the LM steps written out (fewer GPU
    # kernels at B = 1, longer compile), the LM point pass "fused" or "materialized"
    unroll_lm: bool = False
    lm_pass: str = _E.lm_pass


@dataclasses.dataclass
class CellConf:
    """This job's value on every axis (None: the profile's / the engine's own value)."""

    profile: str = "lk_anchored"  # conf/profile/<name>.yaml, or "default" (TrackerProfile())
    pixel_noise_scale: float = 1.0  # multiplies the profile's pixel σ
    pixel_sigma_px: float | None = None  # absolute pixel σ (replaces profile σ × scale)
    depth_sigma_rel: float | None = None  # depth σ / z
    outlier_rate: float | None = None  # outliers per point and frame
    dropout_rate: float | None = None  # i.i.d. dropouts per point and frame
    gains: str = "paper"  # a key of gain_sets
    ransac_threshold_m: float = DEFAULT_THRESHOLD_M  # RANSAC inlier distance, metres
    tilt_deg: float | None = None  # static: plane tilt fixed for every world (None: drawn)
    num_keypoints: int | None = None  # static: overrides engine.num_keypoints
    num_hypotheses: int | None = None  # static: overrides engine.num_hypotheses


@dataclasses.dataclass
class VmapConf:
    """Traced axes expanded inside one job (lists; their product × worlds runs vmapped)."""

    profile: list[str] | None = None
    pixel_noise_scale: list[float] | None = None
    pixel_sigma_px: list[float] | None = None
    depth_sigma_rel: list[float] | None = None
    outlier_rate: list[float] | None = None
    dropout_rate: list[float] | None = None
    gains: list[str] | None = None
    ransac_threshold_m: list[float] | None = None


def _default_gain_sets() -> dict[str, list[float]]:
    return {"paper": [PAPER_KP, PAPER_KD], "soft": [0.1, 0.2], "stiff": [0.4, 0.3]}


@dataclasses.dataclass
class AblateConf:
    """Top level of experiments/ablate.py."""

    name: str = "ablation"  # names the output directory
    worlds: int = 64  # worlds per cell
    seed: int = 0  # world keys (the same in every cell)
    max_batch: int = 1024  # worlds per Engine.run call (memory); chunks are padded to it
    world: WorldConf = field(default_factory=WorldConf)
    engine: EngineConf = field(default_factory=EngineConf)
    cell: CellConf = field(default_factory=CellConf)
    vmap: VmapConf = field(default_factory=VmapConf)
    # name -> [kp, kd], per-step PD gains (paper: 0.2, 0.3)
    gain_sets: dict[str, list[float]] = field(default_factory=_default_gain_sets)
    # Directory of the tracker profiles (<name>.yaml). None: the app fills in its own
    # conf/profile (experiments/ablate.py: from Hydra's config search path).
    profile_dir: str | None = None
    jax_cache_dir: str | None = "~/.cache/kpservo/jax"  # persistent XLA cache (None: off)
    aggregate: bool = True  # aggregate the run / sweep directory when it ends
    write_worlds: bool = True  # write results.csv (a row per world)
    distributed: DistributedConf = field(default_factory=DistributedConf)  # several processes


def register_configs() -> None:
    """Register the schema (``ablate_schema``) in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="ablate_schema", node=AblateConf)


def load_conf(cfg) -> AblateConf:
    """The composed OmegaConf -> AblateConf, refusing keys added with ``+`` that no field
    reads and NaN/inf in any float field (ValueError naming the dotted key)."""
    from omegaconf import OmegaConf

    conf: AblateConf = OmegaConf.to_object(cfg)
    unknown = unknown_keys(cfg, conf)
    if unknown:
        raise ValueError(f"unknown config keys {unknown} (see AblateConf for the fields)")
    check_finite(conf)
    return conf


# ---------------------------------------------------------------------------------------------
# Cells, the job's EngineConfig, tracker profiles
# ---------------------------------------------------------------------------------------------


def expand_cells(conf: AblateConf) -> list[dict[str, Any]]:
    """The job's cells: ``conf.cell`` crossed with every list in ``conf.vmap`` -> [axis dict]."""
    base = dataclasses.asdict(conf.cell) if dataclasses.is_dataclass(conf.cell) else dict(conf.cell)
    vm = dataclasses.asdict(conf.vmap) if dataclasses.is_dataclass(conf.vmap) else dict(conf.vmap)
    lists = {k: list(v) for k, v in vm.items() if v is not None}
    for k, v in lists.items():
        if k not in TRACED_AXES:
            raise ValueError(f"vmap.{k}: static axes change shapes; sweep them over jobs "
                             f"(multirun: cell.{k}=a,b)")  # fmt: skip
        if not v:
            raise ValueError(f"vmap.{k} is empty")
    cells = []
    names = list(lists)
    for combo in itertools.product(*(lists[k] for k in names)):
        c = dict(base)
        c.update(dict(zip(names, combo, strict=True)))
        cells.append(c)
    for name, g in conf.gain_sets.items():
        ok = len(g) == 2 and all(isinstance(v, int | float) and math.isfinite(v) for v in g)
        if not ok or not g[0] > 0 or not g[1] >= 0:
            raise ValueError(f"gain_sets.{name}={list(g)}: need [kp, kd], finite, kp > 0, kd >= 0")
    for c in cells:
        if c["gains"] not in conf.gain_sets:
            raise ValueError(f"gains {c['gains']!r} not in gain_sets {sorted(conf.gain_sets)}")
    return cells


def engine_config(conf: AblateConf, cell: dict[str, Any] | None = None):
    """EngineConfig of a job (the static axes of ``cell`` override ``conf.engine``)."""
    from kpservo.batch.params import EngineConfig
    from kpservo.sim.tshape import TShapeConfig

    cell = cell if cell is not None else dataclasses.asdict(conf.cell)
    w, e = conf.world, conf.engine
    world = TShapeConfig(
        fovy_deg=w.fovy_deg, slide_range_m=w.slide_range_m, hinge_range_deg=w.hinge_range_deg,
        max_tilt_deg=w.max_tilt_deg, tilt_deg=cell.get("tilt_deg"), dt_s=w.dt_s,
        substeps=w.substeps,
    )  # fmt: skip
    return EngineConfig(
        world=world,
        num_keypoints=cell.get("num_keypoints") or e.num_keypoints,
        num_hypotheses=cell.get("num_hypotheses") or e.num_hypotheses,
        ident_steps=e.ident_steps,
        servo_steps=e.servo_steps,
        ransac_min_inliers=e.ransac_min_inliers,
        ident_init_fraction=e.ident_init_fraction,
        servo_range_fraction=e.servo_range_fraction,
        tol_t_m=e.tol_t_m,
        tol_r_deg=e.tol_r_deg,
        hold_steps=e.hold_steps,
        derivative_alpha=e.derivative_alpha,
        unroll_lm=e.unroll_lm,
        lm_pass=e.lm_pass,
    )


def load_profile(name_or_path: str, profile_dir: str | Path | None = None):
    """A tracker profile -> (TrackerProfile, Path | None).

    ``name_or_path``: "default" (``TrackerProfile()``), a path to a .yaml file, or a name,
    read as ``profile_dir/<name>.yaml``. Unknown keys, a missing file and a name without a
    (existing) ``profile_dir`` are ValueErrors naming the path."""
    from kpservo.sim.observe import TrackerProfile

    if name_or_path == "default":
        return TrackerProfile(), None
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml"):
        if profile_dir is None:
            raise ValueError(
                f"tracker profile {name_or_path!r}: a profile name needs a profile directory "
                "(profile_dir=.../conf/profile), or give a .yaml path"
            )
        d = Path(profile_dir)
        if not d.is_dir():
            raise ValueError(f"tracker profile {name_or_path!r}: profile directory {d} does not "
                             "exist (set profile_dir)")  # fmt: skip
        p = d / f"{name_or_path}.yaml"
        if not p.is_file():
            have = sorted(q.stem for q in d.glob("*.yaml"))
            raise ValueError(f"tracker profile {name_or_path!r}: no file {p} (available: "
                             f"{have}); run scripts/calibrate_profiles.py")  # fmt: skip
    if not p.is_file():
        raise ValueError(f"tracker profile {name_or_path!r}: no file {p}")

    import yaml

    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{p}: a profile must be a mapping of TrackerProfile fields")
    names = {f.name for f in dataclasses.fields(TrackerProfile)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"{p}: unknown TrackerProfile fields {sorted(unknown)}")
    kw = {k: (bool(v) if k == "quantise" else int(v) if k == "num_fourier" else float(v))
          for k, v in data.items()}  # fmt: skip
    return TrackerProfile(**kw), p


def cell_profile(
    cell: dict[str, Any], cache: dict | None = None, profile_dir: str | Path | None = None
):
    """The TrackerProfile a cell runs with: the named profile (``load_profile``, from
    ``profile_dir``), its pixel σ scaled by ``pixel_noise_scale`` (or replaced by
    ``pixel_sigma_px``), the other overrides applied."""
    cache = {} if cache is None else cache
    name = cell["profile"]
    if name not in cache:
        cache[name] = load_profile(name, profile_dir)[0]
    prof = cache[name]
    if cell.get("pixel_noise_scale", 1.0) < 0:
        raise ValueError(f"pixel_noise_scale must be >= 0, got {cell['pixel_noise_scale']}")
    sigma = prof.pixel_sigma_px * cell.get("pixel_noise_scale", 1.0)
    if cell.get("pixel_sigma_px") is not None:
        sigma = cell["pixel_sigma_px"]
    kw = {"pixel_sigma_px": float(sigma)}
    for k in ("depth_sigma_rel", "outlier_rate", "dropout_rate"):
        if cell.get(k) is not None:
            kw[k] = float(cell[k])
    for k, v in kw.items():
        if not v >= 0 or (k.endswith("_rate") and v > 1):
            raise ValueError(f"cell {k}={v}: out of range")
    return dataclasses.replace(prof, **kw)


def effective_axes(cell: dict[str, Any], profile, gain_sets: dict) -> dict[str, Any]:
    """The cell's axis values plus what they resolve to (effective noise, kp, kd)."""
    kp, kd = gain_sets[cell["gains"]]
    out = {k: cell.get(k) for k in TRACED_AXES + STATIC_AXES}
    out.update({
        "eff_pixel_sigma_px": float(profile.pixel_sigma_px),
        "eff_depth_sigma_rel": float(profile.depth_sigma_rel),
        "eff_outlier_rate": float(profile.outlier_rate),
        "eff_dropout_rate": float(profile.dropout_rate),
        "eff_burst_start_rate": float(profile.burst_start_rate),
        "kp": float(kp),
        "kd": float(kd),
    })  # fmt: skip
    return out
