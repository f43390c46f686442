"""Benchmark kpservo.sim: MJX batch stepping vs MuJoCo on the CPU, and rendering.

    python scripts/bench_sim.py [--quick] [--out results/bench_sim.json]

1. MJX: ``MJXWorld.step_batch`` (jit, vmap over B worlds; each control step = ``substeps``
   physics steps in lax.scan) for B = 1 ... 4096 on a CPU, up to 16384 when JAX sees a GPU.
   Baseline beside it: MuJoCo (C, float64) stepping the same model in a Python loop over worlds,
   the same substeps, qvel/ctrl set as ``TShapeWorld.apply`` does. The loop's rate per world
   does not depend on B, so it is measured once, on 64 worlds x 10 control steps, and set
   beside every B (the ratio is MJX's batch rate over that).
2. Rendering: ``TShapeWorld.capture`` (one pass, RGB + metric depth, with and without depth
   noise) beside ``mujoco.Renderer`` rendering RGB only, 640x400.

Medians of repeats after a warm-up. Prints a table and writes JSON (with the machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.sim.mjx_world import MJXWorld  # noqa: E402
from kpservo.sim.tshape import TShapeConfig, TShapeWorld  # noqa: E402
from kpservo.timing import median_time  # noqa: E402


def bench_mjx(world: MJXWorld, batch: int, steps: int, repeats: int) -> float:
    """Seconds per control step of the whole batch."""
    keys = jax.random.split(jax.random.key(0), batch)
    state = world.reset_batch(keys)
    u = 0.02 * jax.random.normal(jax.random.key(1), (batch, 3))

    @jax.jit
    def run(s):
        def body(s, _):
            return world.step_batch(s, u), None

        return jax.lax.scan(body, s, None, length=steps)[0]

    jax.block_until_ready(run(state))  # compile + warm-up

    def once():
        jax.block_until_ready(run(state))

    return median_time(once, repeats, warmup=0)[0] / steps


def bench_cpu_loop(config: TShapeConfig, worlds: int, steps: int, repeats: int) -> float:
    """Seconds per control step per world: MuJoCo in a Python loop."""
    w = TShapeWorld(config)
    model = w.model
    datas = [mujoco.MjData(model) for _ in range(worlds)]
    rng = np.random.default_rng(0)
    u = 0.02 * rng.standard_normal((worlds, 3))

    def once():
        for _ in range(steps):
            for d, uk in zip(datas, u):
                d.ctrl[:] = uk
                d.qvel[:] = uk
                for _ in range(config.substeps):
                    mujoco.mj_step(model, d)

    once()
    return median_time(once, repeats, warmup=0)[0] / (steps * worlds)


def bench_render(config: TShapeConfig, frames: int) -> dict:
    out = {}
    with TShapeWorld(config) as w:
        for noisy in (False, True):
            w.capture(noisy=noisy)  # warm-up (context, textures upload)
            t = [0.0] * frames
            for i in range(frames):
                t0 = time.perf_counter()
                w.capture(noisy=noisy)
                t[i] = time.perf_counter() - t0
            key = "capture_rgbd_noisy_ms" if noisy else "capture_rgbd_clean_ms"
            out[key] = 1e3 * statistics.median(t)
        r = mujoco.Renderer(w.model, config.height, config.width)
        try:
            r.update_scene(w.data, camera="cam")
            r.render()
            t = []
            for _ in range(frames):
                t0 = time.perf_counter()
                r.update_scene(w.data, camera="cam")
                r.render()
                t.append(time.perf_counter() - t0)
            out["mujoco_renderer_rgb_ms"] = 1e3 * statistics.median(t)
            r.enable_depth_rendering()
            t = []
            for _ in range(frames):
                t0 = time.perf_counter()
                r.update_scene(w.data, camera="cam")
                r.disable_depth_rendering()
                r.render()
                r.enable_depth_rendering()
                r.render()
                t.append(time.perf_counter() - t0)
            out["mujoco_renderer_rgb_plus_depth_ms"] = 1e3 * statistics.median(t)
        finally:
            r.close()
    out["rgbd_speedup_vs_mujoco_renderer"] = (
        out["mujoco_renderer_rgb_plus_depth_ms"] / out["capture_rgbd_clean_ms"]
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    ap.add_argument("--out", default="results/bench_sim.json")
    args = ap.parse_args(argv)

    gpu = any(d.platform == "gpu" for d in jax.devices())
    sizes = [1, 16, 256, 1024, 4096] + ([16384] if gpu else [])
    if args.quick:
        sizes = [1, 64, 1024]
    repeats = 3 if args.quick else 5
    config = TShapeConfig(seed=0)
    world = MJXWorld(config)

    rows = []
    t_cpu = bench_cpu_loop(config, 64, 10, repeats)
    cpu_rate = 1.0 / t_cpu
    print(f"{'B':>6} {'MJX ctrl steps/s':>17} {'MJX phys steps/s':>17} "
          f"{'CPU loop ctrl/s':>16} {'ratio':>7}")  # fmt: skip
    for b in sizes:
        steps = 5 if b >= 1024 else 20
        t_mjx = bench_mjx(world, b, steps, repeats)
        mjx_rate = b / t_mjx
        row = {
            "B": b,
            "mjx_control_steps_per_s": mjx_rate,
            "mjx_physics_steps_per_s": mjx_rate * config.substeps,
            "mjx_ms_per_batch_step": 1e3 * t_mjx,
            "cpu_loop_control_steps_per_s": cpu_rate,
            "cpu_loop_physics_steps_per_s": cpu_rate * config.substeps,
            "cpu_loop_worlds_measured": 64,
            "ratio_mjx_over_cpu_loop": mjx_rate / cpu_rate,
        }
        rows.append(row)
        print(f"{b:>6} {mjx_rate:>17.0f} {mjx_rate * config.substeps:>17.0f} "
              f"{cpu_rate:>16.0f} {mjx_rate / cpu_rate:>7.2f}")  # fmt: skip

    try:
        render = bench_render(config, frames=10 if args.quick else 30)
    except Exception as exc:  # a GPU host without EGL still reports the MJX figures
        render = {"error": f"{type(exc).__name__}: {exc}"}
    print("render (640x400):", {k: round(v, 2) if isinstance(v, float) else v
                                for k, v in render.items()})  # fmt: skip

    result = {
        "benchmark": "sim",
        "command": "python scripts/bench_sim.py" + (" --quick" if args.quick else ""),
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],
            "jax_devices": [str(d) for d in jax.devices()],
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
        },
        "config": {
            "substeps": config.substeps,
            "dt_s": config.dt_s,
            "timestep_s": config.timestep_s,
            "repeats": repeats,
            "statistic": "median",
        },
        "mjx_vs_cpu_loop": rows,
        "render": render,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
