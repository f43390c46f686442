"""One ablation job: every (cell, world) in vmapped ``Engine.run`` calls (chunks of
``max_batch`` worlds), the per-world success, a summary row per cell, results.csv /
summary.json."""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from kpservo.batch.ablation.config import (
    AblateConf,
    cell_profile,
    effective_axes,
    engine_config,
    expand_cells,
)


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


def wilson_overlap(
    k1: int, n1: int, k2: int, n2: int
) -> tuple[tuple[float, float], tuple[float, float], bool]:
    """Two binomial rates k1/n1 and k2/n2 -> (their Wilson 95 % intervals, whether they
    overlap)."""
    (lo1, hi1), (lo2, hi2) = wilson_interval(k1, n1), wilson_interval(k2, n2)
    return (lo1, hi1), (lo2, hi2), bool(lo1 <= hi2 and lo2 <= hi1)


def success_mask(metrics: dict[str, np.ndarray]) -> np.ndarray:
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
    # The engine's exported programs beside it, so that a warm job skips tracing too.
    from kpservo.batch.exported import set_export_dir

    set_export_dir(os.path.join(p, "exported"))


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

    from kpservo.batch import make_engine, make_params

    cells = expand_cells(conf)
    if conf.worlds < 1:
        raise ValueError(f"worlds must be >= 1, got {conf.worlds}")
    cfg = engine_config(conf, cells[0])
    cache: dict = {}
    profiles = [cell_profile(c, cache, conf.profile_dir) for c in cells]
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
