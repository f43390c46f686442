"""Ablation sweeps over the batch engine: cells, one vmapped run per job, aggregation, plots.

Vocabulary:

- an **axis** is one thing an ablation varies: tracker profile, pixel noise, depth noise,
  outlier rate, dropout rate, gains, RANSAC threshold (all *traced*: SweepParams leaves), or
  plane tilt, keypoint count, hypothesis count (all *static*: they change EngineConfig, so
  shapes, so the compiled program);
- a **cell** is one value per axis, evaluated over ``worlds`` worlds (the same world keys in
  every cell: common random numbers, so cells differ by their axis values, not by the draw);
- a **job** is one Hydra run (one process, one Engine, one compile): its fixed ``cell`` values
  crossed with the lists in ``vmap`` (traced axes only), every (cell, world) pair in the same
  ``Engine.run`` (in chunks of ``max_batch`` worlds). Static axes are swept over jobs by Hydra
  multirun (``cell.num_keypoints=64,128``), and so may traced ones be, to spread jobs over
  processes or cluster nodes.

A job writes ``results.csv`` (a row per world: the cell's axis values, then the engine's
metrics) and ``summary.json`` (a row per cell); ``aggregate(sweep_dir)`` gathers every
``summary.json`` below a directory into ``summary.csv``, ``summary.md`` and the plots.

Success, per world: the identification found (d_t, d_r) = (2, 1) and the TRUE final error is
within the engine's tolerances (``converged``). Rates come with Wilson 95 % intervals.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import time
from dataclasses import field
from pathlib import Path
from typing import Any

import numpy as np

from kpservo.batch.distributed import DistributedConf, is_lead_process  # issue 17

ROOT = Path(__file__).resolve().parents[2]
PROFILE_DIR = ROOT / "conf" / "profile"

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
    """kpservo.batch.rollout.EngineConfig's knobs (static: one compile per distinct value)."""

    num_keypoints: int = 128  # N body keypoints per world
    num_hypotheses: int = 128  # H RANSAC hypotheses per pose
    ident_steps: int = 120  # T, excitation steps (paper)
    servo_steps: int = 300  # servo steps before giving up
    ransac_min_inliers: int = 6  # fewer final inliers -> pose not ok
    ident_init_fraction: float = 0.25  # reference pose drawn within this fraction of the ranges
    servo_range_fraction: float = 0.5  # start/goal drawn within this fraction of the ranges
    tol_t_m: float = 0.005  # success: true final translation error, metres
    tol_r_deg: float = 1.0  # success: true final rotation error, degrees
    hold_steps: int = 5  # PD: in-tolerance steps before it stops
    derivative_alpha: float = 0.3  # PD derivative low-pass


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
    ransac_threshold_m: float = 0.02  # RANSAC inlier distance, metres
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
    return {"paper": [0.2, 0.3], "soft": [0.1, 0.2], "stiff": [0.4, 0.3]}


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
    jax_cache_dir: str | None = "~/.cache/kpservo/jax"  # persistent XLA cache (None: off)
    aggregate: bool = True  # aggregate the run / sweep directory when it ends
    write_worlds: bool = True  # write results.csv (a row per world)
    distributed: DistributedConf = field(default_factory=DistributedConf)  # issue 17: processes


def register_configs() -> None:
    """Register the schema (``ablate_schema``) in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="ablate_schema", node=AblateConf)


# ---------------------------------------------------------------------------------------------
# Profiles, statistics
# ---------------------------------------------------------------------------------------------


def load_profile(name_or_path: str, profile_dir: Path | None = None):
    """conf/profile/<name>.yaml (or a path to such a file; "default" = TrackerProfile())
    -> (TrackerProfile, Path | None). Unknown keys and missing files are ValueErrors."""
    from kpservo.sim.observe import TrackerProfile

    if name_or_path == "default":
        return TrackerProfile(), None
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml"):
        p = Path(profile_dir or PROFILE_DIR) / f"{name_or_path}.yaml"
    if not p.is_file():
        have = sorted(q.stem for q in Path(profile_dir or PROFILE_DIR).glob("*.yaml"))
        raise ValueError(f"tracker profile {name_or_path!r}: no file {p} (available: {have}); "
                         "run scripts/calibrate_profiles.py")  # fmt: skip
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


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial rate k/n (95 % by default); (0, 1) when n = 0.
    (E. B. Wilson, JASA 1927.)"""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def success_mask(metrics: dict[str, np.ndarray], config=None) -> np.ndarray:
    """(B,) bool: dimensions found right and true final error within tolerance."""
    return np.asarray(metrics["dims_correct"], bool) & np.asarray(metrics["converged"], bool)


def enable_compilation_cache(path: str | None = "~/.cache/kpservo/jax") -> None:
    """Persist compiled XLA programs across processes (a cell's compile is minutes on a busy
    CPU; every later job with the same static config loads it in seconds)."""
    if not path:
        return
    import jax

    p = os.path.expanduser(path)
    os.makedirs(p, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", p)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# ---------------------------------------------------------------------------------------------
# Cells and jobs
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


def load_conf(cfg) -> AblateConf:
    """The composed OmegaConf -> AblateConf, refusing keys added with ``+`` that no field
    reads and NaN/inf in any float field (ValueError naming the dotted key)."""
    from omegaconf import OmegaConf

    from kpservo.pipeline.appconfig import _check_finite, _unknown_keys

    conf: AblateConf = OmegaConf.to_object(cfg)
    unknown = _unknown_keys(cfg, conf)
    if unknown:
        raise ValueError(f"unknown config keys {unknown} (see AblateConf for the fields)")
    _check_finite(conf)
    return conf


def engine_config(conf: AblateConf, cell: dict[str, Any] | None = None):
    """EngineConfig of a job (the static axes of ``cell`` override ``conf.engine``)."""
    from kpservo.batch.rollout import EngineConfig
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
    )


def cell_profile(cell: dict[str, Any], cache: dict | None = None):
    """The TrackerProfile a cell runs with: the named profile, its pixel σ scaled by
    ``pixel_noise_scale`` (or replaced by ``pixel_sigma_px``), the other overrides applied."""
    cache = {} if cache is None else cache
    name = cell["profile"]
    if name not in cache:
        cache[name] = load_profile(name)[0]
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


def _stack_params(per_cell: list, worlds: int):
    """[SweepParams per cell] -> one SweepParams with (cells × worlds,) leaves."""
    import jax
    import jax.numpy as jnp

    treedefs = {jax.tree_util.tree_structure(p) for p in per_cell}
    if len(treedefs) != 1:
        raise ValueError(
            "the cells' tracker profiles differ in static fields (quantise, num_fourier), so "
            "they cannot share one compiled run: sweep them over jobs (multirun: cell.profile=a,b)"
        )
    return jax.tree_util.tree_map(
        lambda *xs: jnp.repeat(jnp.stack([jnp.asarray(x) for x in xs]), worlds, axis=0), *per_cell
    )


def run_job(conf: AblateConf, out_dir: str | Path | None = None, engine=None, log=print) -> dict:
    """Run one job: every cell of ``expand_cells(conf)`` over ``conf.worlds`` worlds, vmapped.

    Writes ``results.csv`` and ``summary.json`` into ``out_dir`` (when given). Returns
    {"cells": [summary row per cell], "metrics": {name: (cells·worlds,)}, "axes": [...]}.
    """
    import jax
    import jax.numpy as jnp

    from kpservo.batch.rollout import make_engine, make_params

    cells = expand_cells(conf)
    if conf.worlds < 1:
        raise ValueError(f"worlds must be >= 1, got {conf.worlds}")
    cfg = engine_config(conf, cells[0])
    cache: dict = {}
    profiles = [cell_profile(c, cache) for c in cells]
    params = []
    for c, p in zip(cells, profiles, strict=True):
        kp, kd = conf.gain_sets[c["gains"]]
        params.append(make_params(kp=kp, kd=kd, ransac_threshold_m=c["ransac_threshold_m"],
                                  profile=p))  # fmt: skip
    stacked = _stack_params(params, conf.worlds)
    world_keys = jax.random.split(jax.random.key(conf.seed), conf.worlds)
    keys = jnp.tile(world_keys, len(cells))  # common random numbers across cells
    total = len(cells) * conf.worlds
    engine = engine if engine is not None else make_engine(cfg)
    nd = engine.num_devices
    chunk = min(conf.max_batch, total)
    chunk = int(math.ceil(chunk / nd) * nd)
    t0 = time.perf_counter()
    parts = []
    for start in range(0, total, chunk):
        idx = np.arange(start, start + chunk) % total  # pad the last chunk (same shape)
        m = engine.run(keys[idx], jax.tree_util.tree_map(lambda x, i=idx: x[i], stacked))
        n_real = min(chunk, total - start)
        parts.append({k: v[:n_real] for k, v in m.items()})
        log(f"  worlds {start + n_real}/{total}: {time.perf_counter() - t0:.1f} s")
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    wall = time.perf_counter() - t0
    metrics["success"] = success_mask(metrics)
    axes = [effective_axes(c, p, conf.gain_sets) for c, p in zip(cells, profiles, strict=True)]
    rows = [summarize(metrics, slice(i * conf.worlds, (i + 1) * conf.worlds), axes[i])
            for i in range(len(cells))]  # fmt: skip
    for r in rows:
        r["job_wall_s"] = wall
        r["worlds_per_s"] = total / wall
        r["engine"] = {"num_keypoints": cfg.num_keypoints, "num_hypotheses": cfg.num_hypotheses,
                       "ident_steps": cfg.ident_steps, "servo_steps": cfg.servo_steps}  # fmt: skip
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if conf.write_worlds:
            write_world_csv(out / "results.csv", metrics, axes, conf.worlds)
        (out / "summary.json").write_text(json.dumps(rows, indent=2))
    return {"cells": rows, "metrics": metrics, "axes": axes}


def summarize(metrics: dict[str, np.ndarray], sl: slice, axes: dict) -> dict:
    """One cell's summary row from the per-world metrics in ``sl``."""
    ok = metrics["success"][sl]
    n = int(ok.size)
    k = int(ok.sum())
    lo, hi = wilson_interval(k, n)
    steps = metrics["steps_to_converge"][sl][ok]
    row = dict(axes)
    row.update({
        "worlds": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci95_low": lo,
        "success_ci95_high": hi,
        "dims_correct_rate": float(np.mean(metrics["dims_correct"][sl])),
        "fit_ok_rate": float(np.mean(metrics["fit_ok"][sl])),
        "converged_given_dims_rate": float(
            np.mean(metrics["converged"][sl][metrics["dims_correct"][sl]])
        ) if np.any(metrics["dims_correct"][sl]) else float("nan"),
        "median_final_error_translation_m": _median(metrics["final_error_translation_m"][sl]),
        "median_final_error_rotation_deg": _median(metrics["final_error_rotation_deg"][sl]),
        # over the successful worlds (a failure has no step count to converge)
        "median_steps": float(np.median(steps)) if steps.size else float("nan"),
        "median_ransac_inliers": float(np.median(metrics["ransac_inliers_mean"][sl])),
        "median_plane_error_deg": float(np.median(metrics["plane_error_deg"][sl])),
    })  # fmt: skip
    return row


def _median(x) -> float:
    return float(np.median(x))


def write_world_csv(path: Path, metrics: dict, axes: list[dict], worlds: int) -> None:
    names = list(axes[0])
    mnames = list(metrics)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["cell", "world", *names, *mnames])
        for i, ax in enumerate(axes):
            for j in range(worlds):
                b = i * worlds + j
                w.writerow(
                    [i, j, *(ax[k] for k in names), *(_plain(metrics[m][b]) for m in mnames)]
                )


def _plain(x):
    x = np.asarray(x)
    if x.dtype == bool:
        return int(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    return float(f"{float(x):.6g}")


# ---------------------------------------------------------------------------------------------
# Aggregation
# ---------------------------------------------------------------------------------------------

SUMMARY_COLUMNS = (
    "profile", "eff_pixel_sigma_px", "pixel_noise_scale", "pixel_sigma_px", "eff_depth_sigma_rel",
    "eff_outlier_rate", "eff_dropout_rate", "gains", "kp", "kd", "ransac_threshold_m", "tilt_deg",
    "num_keypoints", "num_hypotheses", "worlds", "successes", "success_rate", "success_ci95_low",
    "success_ci95_high", "dims_correct_rate", "median_final_error_translation_m",
    "median_final_error_rotation_deg", "median_steps", "median_ransac_inliers", "job",
)  # fmt: skip


def aggregate(sweep_dir: str | Path, *, plots: bool = True) -> list[dict]:
    """Collect every ``summary.json`` below ``sweep_dir`` into one table (a row per cell);
    write ``summary.csv``, ``summary.md`` and the plots (PNG) into ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    files = sorted(p for p in sweep_dir.rglob("summary.json") if p.parent != sweep_dir)
    if not files and (sweep_dir / "summary.json").is_file():
        files = [sweep_dir / "summary.json"]
    if not files:
        raise ValueError(f"no summary.json below {sweep_dir}: nothing to aggregate")
    rows = []
    for f in files:
        try:
            data = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from exc
        for r in data:
            r = dict(r)
            r.pop("engine", None)
            r["job"] = str(f.parent.relative_to(sweep_dir)) or "."
            rows.append(r)
    rows.sort(key=lambda r: tuple(_sort_key(r.get(k)) for k in SUMMARY_COLUMNS[:13]))
    cols = [c for c in SUMMARY_COLUMNS if any(c in r for r in rows)]
    with open(sweep_dir / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (sweep_dir / "summary.md").write_text(markdown_table(rows))
    if plots:
        make_plots(rows, sweep_dir)
    return rows


def _sort_key(v):
    if v is None:
        return (0, "")
    if isinstance(v, (int, float)):
        return (1, float(v))
    return (2, str(v))


def varying_axes(rows: list[dict]) -> list[str]:
    """Axes whose value differs between rows."""
    out = []
    for k in TRACED_AXES + STATIC_AXES:
        if len({json.dumps(r.get(k)) for r in rows}) > 1:
            out.append(k)
    return out


def markdown_table(rows: list[dict]) -> str:
    vary = varying_axes(rows)
    show = [k for k in vary if k not in ("pixel_noise_scale",)]
    if "pixel_noise_scale" in vary or "pixel_sigma_px" in vary:
        show.append("eff_pixel_sigma_px")
    head = show + ["worlds", "success (95 % CI)", "dims correct", "median final t (mm)",
                   "median final r (deg)", "median steps"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        vals = [_fmt(r.get(k)) for k in show]
        vals += [
            str(r["worlds"]),
            f"{r['success_rate']:.2f} [{r['success_ci95_low']:.2f}, {r['success_ci95_high']:.2f}]",
            f"{r['dims_correct_rate']:.2f}",
            f"{1e3 * r['median_final_error_translation_m']:.2f}",
            f"{r['median_final_error_rotation_deg']:.2f}",
            _fmt(r["median_steps"]),
        ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def _pool(rows: list[dict]) -> tuple[float, float, float, int]:
    k = sum(r["successes"] for r in rows)
    n = sum(r["worlds"] for r in rows)
    lo, hi = wilson_interval(k, n)
    return k / max(n, 1), lo, hi, n


def _group(rows, keys):
    out: dict = {}
    for r in rows:
        out.setdefault(tuple(json.dumps(r.get(k)) for k in keys), []).append(r)
    return out


def make_plots(rows: list[dict], out_dir: Path) -> list[Path]:
    """success vs noise (panel per gain set, line per profile), success vs gains, success per
    tracker, and success vs every other varying axis; Wilson 95 % bars; rates pooled over the
    axes a plot does not show."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vary = varying_axes(rows)
    written = []
    profiles = sorted({r["profile"] for r in rows})
    noise = next((a for a in NOISE_AXES if a in vary), None)

    def line_plot(ax, sub, xkey, categorical=False):
        for prof in profiles:
            pr = [r for r in sub if r["profile"] == prof]
            if not pr:
                continue
            groups = _group(pr, [xkey])
            xs, ys, lo, hi = [], [], [], []
            for g, rs in groups.items():
                p, l_, h_, _ = _pool(rs)
                xs.append(json.loads(g[0]))
                ys.append(p)
                lo.append(max(p - l_, 0.0))  # rounding can put a bound a hair past p
                hi.append(max(h_ - p, 0.0))
            order = sorted(range(len(xs)), key=lambda i: _sort_key(xs[i]))
            xs = [xs[i] for i in order]
            xv = list(range(len(xs))) if categorical else xs
            ax.errorbar(xv, [ys[i] for i in order], yerr=[[lo[i] for i in order],
                        [hi[i] for i in order]], marker="o", capsize=3, label=prof)  # fmt: skip
            if categorical:
                ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.set_ylabel("success rate")

    if noise is not None:
        xkey = "eff_pixel_sigma_px" if noise in ("pixel_sigma_px", "pixel_noise_scale") else noise
        panels = sorted({r["gains"] for r in rows}) if "gains" in vary else [None]
        fig, axs = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
        for ax, g in zip(axs[0], panels, strict=True):
            sub = [r for r in rows if g is None or r["gains"] == g]
            line_plot(ax, sub, xkey)
            if xkey == "eff_pixel_sigma_px":
                ax.set_xscale("log", base=2)
            ax.set_xlabel({"eff_pixel_sigma_px": "pixel noise σ (px)"}.get(xkey, xkey))
            if g is not None:
                kp, kd = sub[0]["kp"], sub[0]["kd"]
                ax.set_title(f"gains {g} (kp {kp:g}, kd {kd:g})")
        axs[0][0].legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_vs_noise.png"))
    if "gains" in vary:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
        line_plot(ax, rows, "gains", categorical=True)
        ax.set_xlabel("gain set" + (f" (pooled over {noise})" if noise else ""))
        ax.legend(fontsize=8)
        gains = sorted({r["gains"] for r in rows})
        for i, prof in enumerate(profiles):
            ys = []
            for g in gains:
                med = [r["median_steps"] for r in rows if r["profile"] == prof
                       and r["gains"] == g and not math.isnan(r["median_steps"])]  # fmt: skip
                ys.append(float(np.mean(med)) if med else float("nan"))
            ax2.plot(range(len(gains)), ys, marker="o", color=f"C{i}", label=prof)
        ax2.set_xticks(range(len(gains)), gains)
        ax2.set_xlabel("gain set")
        ax2.set_ylabel("steps to converge (mean of cell medians)")
        ax2.grid(alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_vs_gains.png"))
    if len(profiles) > 1:
        fig, ax = plt.subplots(figsize=(1.2 * len(profiles) + 2, 3.6))
        for i, prof in enumerate(profiles):
            p, lo, hi, n = _pool([r for r in rows if r["profile"] == prof])
            ax.bar(i, p, yerr=[[max(p - lo, 0.0)], [max(hi - p, 0.0)]], capsize=4, color=f"C{i}")
        ax.set_xticks(range(len(profiles)), profiles)
        ax.set_ylim(0, 1.03)
        ax.set_ylabel("success rate (pooled)")
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_per_tracker.png"))
    for a in vary:
        if a in ("profile", "gains", noise, "pixel_noise_scale"):
            continue
        fig, ax = plt.subplots(figsize=(4.5, 3.6))
        line_plot(ax, rows, a, categorical=a == "tilt_deg" and None in {r[a] for r in rows})
        ax.set_xlabel(a)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"success_vs_{a}.png"))
    return written


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Hydra callback: aggregate when a run or a sweep ends
# ---------------------------------------------------------------------------------------------

try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover - hydra is a dependency of the apps only
    _HydraCallback = object


class AggregateCallback(_HydraCallback):
    """``hydra.callbacks``: after a single run, aggregate its directory; after a multirun, the
    sweep directory (runs in the launching process, whatever the launcher)."""

    def on_run_end(self, config, **kwargs) -> None:
        if config.get("aggregate", True) and is_lead_process():  # issue 17: process 0 only
            _aggregate_quietly(Path(config.hydra.runtime.output_dir))

    def on_multirun_end(self, config, **kwargs) -> None:
        if config.get("aggregate", True):
            _aggregate_quietly(Path(config.hydra.sweep.dir))


def _aggregate_quietly(path: Path) -> None:
    import logging

    log = logging.getLogger("kpservo.ablate")
    try:
        rows = aggregate(path)
        log.info("aggregated %d cells into %s (summary.csv, summary.md, plots)", len(rows), path)
    except ValueError as exc:
        log.warning("aggregation skipped: %s", exc)
