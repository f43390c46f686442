"""Closed-loop control steps per second of the batch engine, beside a per-rollout loop.

One closed-loop control step = MJX physics (``substeps`` steps) → keypoint-level observation →
RANSAC-KU against the reference keypoints → masked configuration → PD → u, for one world.

Measured here, in one run:

1. the engine's servo loop for B worlds (B = 1, 4, 16, … up to ``--max-batch``): fixed-length
   chunks of ``--steps`` steps, carries donated, timed with ``block_until_ready`` (median of
   ``--repeats`` after a warm-up); steps/s = B × steps / time;
2. the baseline: the same loop one rollout at a time in plain Python — MuJoCo CPU stepping
   the same MJCF (``substeps`` ``mj_step`` per control step), a NumPy twin of the observation
   model, NumPy RANSAC-Kabsch vectorised over hypotheses (same H, LO refits, final refit), the
   configuration map and PD in NumPy;
3. scaling with N (keypoints) and H (hypotheses) at a fixed B;
4. the floor: FLOPs and bytes of one control step (XLA's cost analysis of the compiled
   per-step pieces) over the device's peak rates (GPU: datasheet; CPU: measured matmul and
   copy);
5. optionally (``--devices 1,2,4,8``) weak scaling (``--worlds-per-device`` per device) and
   strong scaling (``--strong-total`` worlds in all) over the first n local devices.

Both sides use the ground-truth identification (``Engine.identify_oracle``) so that every
world is servoed; the work per step does not depend on it (no data-dependent branches).

    python scripts/bench_rollouts.py --quick            # a minute or two on a CPU
    python scripts/bench_rollouts.py --max-batch 4096   # the CPU table
    python scripts/bench_rollouts.py                    # GPU: up to B = 16384
    python scripts/bench_rollouts.py --devices 1,2,4,8  # multi-GPU scaling

Writes results/bench_rollouts.json (``--out``) with the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.batch import EngineConfig, make_engine, make_params  # noqa: E402
from kpservo.batch.loop_baseline import bench_baseline  # noqa: E402
from kpservo.timing import median_time  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# Datasheet peaks (dense fp32 without tensor cores, HBM bandwidth).
GPU_PEAKS = {
    "H100": (67e12, 3.35e12),  # H100 SXM5
    "H200": (67e12, 4.8e12),
    "A100": (19.5e12, 2.0e12),
}


# ---------------------------------------------------------------------------------------------
# Machine and peak rates
# ---------------------------------------------------------------------------------------------


def machine() -> dict:
    devs = jax.devices()
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in devs],
        "device_kind": devs[0].device_kind,
    }


def peak_rates() -> dict:
    """(flop/s, byte/s): datasheet for known GPUs, else measured (matmul, copy) here."""
    kind = jax.devices()[0].device_kind
    for name, (flops, bw) in GPU_PEAKS.items():
        if name in kind:
            return {"flops_per_s": flops, "bytes_per_s": bw, "source": f"datasheet {name}"}
    n = 2048 if jax.default_backend() != "cpu" else 1024
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    t_mm = median_time(lambda: mm(a).block_until_ready(), 5)[0]
    # In-place (donated) x*2 over 256 MiB: reads and writes every byte, no fresh pages.
    cp = jax.jit(lambda x: x * 2.0, donate_argnums=0)
    box = [jnp.ones((64 * 1024 * 1024,), jnp.float32)]

    def copy():
        box[0] = cp(box[0])
        box[0].block_until_ready()

    t_cp = median_time(copy, 5)[0]
    return {
        "flops_per_s": 2 * n**3 / t_mm,
        "bytes_per_s": 2 * box[0].nbytes / t_cp,
        "source": f"measured: {n}x{n} fp32 matmul, 256 MiB in-place x*2",
    }


# ---------------------------------------------------------------------------------------------
# The engine
# ---------------------------------------------------------------------------------------------


def _tile(tree, b: int):
    """Repeat a batched pytree's worlds to B (identification is set-up, not what is timed)."""

    def leaf(x):
        reps = -(-b // x.shape[0])
        return jnp.concatenate([x] * reps)[:b] if reps > 1 else x[:b]

    return jax.tree_util.tree_map(leaf, tree)


class EngineBench:
    def __init__(self, config: EngineConfig, params, devices=None, ident_worlds: int = 64):
        self.engine = make_engine(config, devices)
        self.params = params
        n = self.engine.num_devices
        b0 = max(n, ident_worlds - ident_worlds % n)
        self.ident = self.engine.identify_oracle(jax.random.split(jax.random.key(1), b0), params)

    def rate(self, b: int, steps: int, repeats: int, count_kernels: bool = False) -> dict:
        """Steps/s of B worlds (chunks of ``steps``, median of ``repeats``), the chunk's first
        call (compile + run) and, with ``count_kernels`` on a GPU, device kernels per step."""
        eng = self.engine
        ident = _tile(self.ident, b)
        keys = jax.random.split(jax.random.key(2), b)
        problem, carry = eng.servo_init(keys, ident, self.params)
        t0 = time.perf_counter()
        carry = eng.advance(problem, carry, steps)  # compile + warm-up
        jax.block_until_ready(carry)
        compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            carry = eng.advance(problem, carry, steps)
            jax.block_until_ready(carry)
            ts.append(time.perf_counter() - t0)
        kernels = None
        if count_kernels and jax.default_backend() != "cpu":
            from kpservo.batch.profiling import traced_kernels

            state = {"carry": carry}

            def chunk():
                state["carry"] = eng.advance(problem, state["carry"], steps)
                return state["carry"]

            ev = traced_kernels(chunk)
            carry = state["carry"]
            kernels = {"per_step": len(ev) / steps, "device_busy_us_per_step": sum(
                us for _, us in ev) / steps}  # fmt: skip
        metrics = eng.finish(problem, carry)
        t = statistics.median(ts)
        return {
            "B": b,
            "devices": eng.num_devices,
            "steps_per_chunk": steps,
            "median_chunk_s": t,
            "steps_per_s": b * steps / t,
            "first_call_s": compile_s,
            "kernels": kernels,
            "finite": bool(np.all(np.isfinite(np.asarray(metrics.final_error_t_m)))),
        }

    def step_cost(self, b: int) -> dict:
        """FLOPs and bytes of one control step per world, from XLA's cost analysis of the
        compiled pieces: observe + RANSAC + config + PD, and one physics substep (× substeps)
        plus the kinematics refresh. (XLA counts a loop body once, hence the pieces.)"""
        eng = self.engine
        cfg = eng.config
        ident = _tile(self.ident, b)
        keys = jax.random.split(jax.random.key(3), b)
        problem, carry = eng.servo_init(keys, ident, self.params)
        world = eng.world

        def control_only(p, c):
            # One step of the loop with the physics replaced by nothing (u is still computed).
            ident = p.ident
            _, k_o, k_r = jax.random.split(c.key, 3)
            T_now = world.body_pose_cam(c.world)
            P_k, valid_k, _ = eng.observer(k_o, p.profile, T_now, ident.body_points, c.obs)
            res = eng.kernels.ransac(k_r, ident.P0, P_k, ident.valid0 & valid_k, p.threshold)
            q = ident.space.to_config(res.pose.R, res.pose.t)
            from kpservo.control import pd_step

            u6, _, _ = pd_step(p.controller, c.pd, q, p.q_goal)
            return u6

        from mujoco import mjx

        zero_u = jnp.zeros(3, jnp.float32)
        chain = world.physics == "chain"

        def substep(c):
            if chain:  # the closed-form substeps are unrolled: one control step's physics
                return world.step(c.world, zero_u).data.xpos
            return mjx.step(world.model, c.world.data).qpos

        def kin(c):
            return mjx.kinematics(world.model, c.world.data).xpos

        def cost(fn, *args):
            comp = jax.jit(jax.vmap(fn)).lower(*args).compile()
            ca = comp.cost_analysis()
            ca = ca[0] if isinstance(ca, list | tuple) else ca
            return float(ca.get("flops", 0.0)) / b, float(ca.get("bytes accessed", 0.0)) / b

        with jax.default_device(jax.devices()[0]):
            problem1 = jax.device_get(problem)
            carry1 = jax.device_get(carry)
            f_c, b_c = cost(control_only, problem1, carry1)
            f_s, b_s = cost(substep, carry1)
            f_k, b_k = cost(kin, carry1)
        # chain: world.step is the whole control step (substeps + kinematics); mjx: XLA counts
        # the scanned substep once, so one substep × substeps plus the kinematics refresh.
        f_phys = f_s if chain else cfg.substeps * f_s + f_k
        b_phys = b_s if chain else cfg.substeps * b_s + b_k
        per_world = lambda tree: sum(x.nbytes for x in jax.tree_util.tree_leaves(tree)) / b
        return {
            # Compulsory traffic: the carry read and written once, the constants read once.
            "bytes_compulsory_per_step": 2 * per_world(carry) + per_world(problem),
            "flops_control": f_c,
            "bytes_control": b_c,
            "physics": world.physics,
            "flops_physics": f_phys,
            "bytes_physics": b_phys,
            "flops_per_step": f_c + f_phys,
            "bytes_per_step": b_c + b_phys,
        }


def analytic_ransac_flops(n: int, h: int, lo: int) -> float:
    """Hand count of the dominant RANSAC terms per problem (multiply-adds × 2): the scoring
    product H × N × 16 (+3 for base and truncation), ~250 per 3-point fit, and per LO round a
    weighted Kabsch (~40 N plus 24 squarings of a 4×4) and two residual passes (~25 N)."""
    score = h * n * (2 * 16 + 3)
    fits = h * 250
    lo_cost = (lo + 1) * (40 * n + 24 * 128 + 2 * 25 * n)
    return float(score + fits + lo_cost + 25 * n)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------


def _fmt_rate(x: float) -> str:
    return f"{x / 1e6:.3f} M" if x >= 1e6 else f"{x / 1e3:.2f} k" if x >= 1e3 else f"{x:.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (smoke run)")
    ap.add_argument("--max-batch", type=int, default=None, help="largest B (CPU 4096, GPU 16384)")
    ap.add_argument("--batches", default=None, help="B values, comma-separated (default 1, 4, …)")
    ap.add_argument("--steps", type=int, default=None, help="control steps per timed chunk")
    ap.add_argument("--repeats", type=int, default=None, help="timed chunks (median)")
    ap.add_argument("--baseline-steps", type=int, default=None)
    ap.add_argument("--keypoints", type=int, default=128)
    ap.add_argument("--hypotheses", type=int, default=128)
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--scaling-batch", type=int, default=None, help="B of the N/H scaling")
    ap.add_argument("--no-scaling", action="store_true", help="skip the N and H scaling")
    ap.add_argument("--estimator", choices=["reprojection", "ku"], default=EngineConfig.estimator,
                    help="the engine's pose estimator (ku: RANSAC-KU alone, the workload the "
                    "floors and the loop baseline were written for)")  # fmt: skip
    ap.add_argument(
        "--devices", type=str, default=None, help="comma list of device counts, e.g. 1,2,4,8"
    )
    ap.add_argument("--worlds-per-device", type=int, default=None, help="weak scaling B/device")
    ap.add_argument("--strong-total", type=int, default=None, help="strong scaling total B")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_rollouts.json")
    args = ap.parse_args(argv)

    gpu = jax.default_backend() != "cpu"
    quick = args.quick
    max_b = args.max_batch or (16384 if gpu else 4096)
    if quick:
        max_b = min(max_b, 1024 if gpu else 256)
    steps = args.steps or (20 if quick else 50)
    repeats = args.repeats or (3 if quick else 5)
    base_steps = args.baseline_steps or (30 if quick else 200)
    batches = [b for b in (1, 4, 16, 64, 256, 1024, 4096, 16384) if b <= max_b]
    if args.batches:
        batches = [int(b) for b in args.batches.split(",")]
    elif quick:
        batches = [b for b in batches if b in (1, 16, 256, 1024)]

    world = dataclasses.replace(EngineConfig().world, substeps=args.substeps)
    config = EngineConfig(world=world, num_keypoints=args.keypoints, num_hypotheses=args.hypotheses,
                          estimator=args.estimator)  # fmt: skip
    params = make_params()
    info = machine()
    print(f"machine: {info['processor'] or info['platform']} | {info['devices']}")
    peaks = peak_rates()
    print(
        f"peak rates ({peaks['source']}): {peaks['flops_per_s'] / 1e12:.3f} TFLOP/s, "
        f"{peaks['bytes_per_s'] / 1e9:.1f} GB/s"
    )

    n_dev_all = len(jax.devices())
    bench = EngineBench(config, params, devices=1)
    print(f"\nloop baseline (MuJoCo CPU + NumPy RANSAC, one rollout), {base_steps} steps ...")
    base = bench_baseline(bench.engine, bench.ident, params, base_steps, 3 if not quick else 1)
    base_rate = base["steps_per_s"]
    print(f"  {base_rate:.0f} control steps/s")

    print(
        f"\nengine (N={config.num_keypoints}, H={config.num_hypotheses}, "
        f"substeps={config.substeps}), chunks of {steps} steps, median of {repeats}"
    )
    print(f"{'B':>6} {'steps/s':>12} {'× loop':>8} {'first call s':>13} {'kernels/step':>13}")
    rows = []
    for b in batches:
        # Kernels per step (a profiler trace of one more chunk) at the smallest and largest B.
        r = bench.rate(b, steps, repeats, count_kernels=b in (batches[0], batches[-1]))
        r["ratio_vs_loop"] = r["steps_per_s"] / base_rate
        rows.append(r)
        kern = f"{r['kernels']['per_step']:.1f}" if r["kernels"] else "-"
        print(
            f"{b:>6} {_fmt_rate(r['steps_per_s']):>12} {r['ratio_vs_loop']:>8.1f} "
            f"{r['first_call_s']:>13.1f} {kern:>13}"
        )
    # The machine is shared: measure the baseline again after the engine and keep the faster
    # of the two (the conservative ratio).
    base2 = bench_baseline(bench.engine, bench.ident, params, base_steps, 3 if not quick else 1)
    base["steps_per_s_before_after"] = [base_rate, base2["steps_per_s"]]
    base_rate = base["steps_per_s"] = max(base_rate, base2["steps_per_s"])
    for r in rows:
        r["ratio_vs_loop"] = r["steps_per_s"] / base_rate
    print(f"loop baseline again: {base2['steps_per_s']:.0f} steps/s; using {base_rate:.0f}")
    best = max(rows, key=lambda r: r["steps_per_s"])

    # Floor from FLOPs and bytes.
    b_cost = min(256, max_b)
    cost = bench.step_cost(b_cost)
    # XLA's "bytes accessed" sums every fusion's operands (mostly cache-resident here), so it
    # bounds traffic from above; the floor uses the compulsory traffic (state in and out).
    t_flop = cost["flops_per_step"] / peaks["flops_per_s"]
    t_byte = cost["bytes_compulsory_per_step"] / peaks["bytes_per_s"]
    floor_rate = 1.0 / max(t_flop, t_byte)
    cost.update(
        analytic_ransac_flops=analytic_ransac_flops(
            config.num_keypoints, config.num_hypotheses, config.ransac_lo_iterations
        ),
        floor_steps_per_s=floor_rate,
        floor_if_all_bytes_from_memory_steps_per_s=1.0
        / max(t_flop, cost["bytes_per_step"] / peaks["bytes_per_s"]),
        bound="compute" if t_flop >= t_byte else "memory",
        best_fraction_of_floor=best["steps_per_s"] / floor_rate,
    )
    cost["best_fraction_of_all_bytes_floor"] = (
        best["steps_per_s"] / cost["floor_if_all_bytes_from_memory_steps_per_s"]
    )
    print(
        f"\nper control step: {cost['flops_per_step'] / 1e6:.3f} MFLOP "
        f"(control {cost['flops_control'] / 1e6:.3f}, physics {cost['flops_physics'] / 1e6:.3f}; "
        f"RANSAC by hand {cost['analytic_ransac_flops'] / 1e6:.3f}), "
        f"{cost['bytes_per_step'] / 1e6:.3f} MB accessed (XLA, upper bound), "
        f"{cost['bytes_compulsory_per_step'] / 1e3:.1f} kB compulsory (state in/out, constants)"
    )
    print(
        f"floor: {_fmt_rate(floor_rate)} steps/s ({cost['bound']}-bound); best measured "
        f"{_fmt_rate(best['steps_per_s'])} = {100 * cost['best_fraction_of_floor']:.1f} % of it"
    )
    print(
        f"floor if every byte XLA counts went through memory: "
        f"{_fmt_rate(cost['floor_if_all_bytes_from_memory_steps_per_s'])} steps/s; best "
        f"measured = {100 * cost['best_fraction_of_all_bytes_floor']:.1f} % of it"
    )

    # Scaling with N and H.
    scaling = []
    if not args.no_scaling:
        b_s = args.scaling_batch or (min(4096, max_b) if gpu else min(256, max_b))
        grid = [("N", 32), ("N", 256), ("H", 32), ("H", 256)]
        if quick:
            grid = [("N", 32), ("H", 32)]
        print(f"\nscaling at B={b_s} (N, H; others at the defaults)")
        print(f"{'N':>5} {'H':>5} {'steps/s':>12}")
        main_row = next((r for r in rows if r["B"] == b_s), None)
        if main_row is None:
            main_row = bench.rate(b_s, steps, repeats)
        scaling.append({"N": config.num_keypoints, "H": config.num_hypotheses, **_pick(main_row)})
        for what, v in grid:
            cfg = dataclasses.replace(
                config, **({"num_keypoints": v} if what == "N" else {"num_hypotheses": v})
            )
            r = EngineBench(cfg, params, devices=1).rate(b_s, steps, repeats)
            scaling.append({"N": cfg.num_keypoints, "H": cfg.num_hypotheses, **_pick(r)})
        for s in sorted(scaling, key=lambda s: (s["N"], s["H"])):
            print(f"{s['N']:>5} {s['H']:>5} {_fmt_rate(s['steps_per_s']):>12}")

    # Multi-device scaling.
    multi = None
    if args.devices:
        counts = [int(c) for c in args.devices.split(",") if c.strip()]
        counts = [c for c in counts if c <= n_dev_all]
        wpd = args.worlds_per_device or (4096 if gpu else 256)
        total = args.strong_total or wpd * max(counts)
        print(f"\ndevices: weak scaling {wpd} worlds/device, strong scaling {total} in all")
        print(f"{'devices':>8} {'weak steps/s':>14} {'eff':>6} {'strong steps/s':>15} {'eff':>6}")
        multi = {"worlds_per_device": wpd, "strong_total": total, "rows": []}
        weak1 = strong1 = None
        for c in counts:
            eb = EngineBench(config, params, devices=c)
            w = eb.rate(wpd * c, steps, repeats)
            s = eb.rate(total, steps, repeats) if total % c == 0 else None
            weak1 = weak1 or w["steps_per_s"]
            strong1 = strong1 or (s["steps_per_s"] if s else None)
            row = {
                "devices": c,
                "weak": _pick(w),
                "weak_efficiency": w["steps_per_s"] / (c * weak1),
                "strong": _pick(s) if s else None,
                "strong_efficiency": (s["steps_per_s"] / (c * strong1)) if s and strong1 else None,
            }
            multi["rows"].append(row)
            print(
                f"{c:>8} {_fmt_rate(w['steps_per_s']):>14} {row['weak_efficiency']:>6.2f} "
                f"{_fmt_rate(s['steps_per_s']) if s else '-':>15} "
                f"{row['strong_efficiency'] if s else float('nan'):>6.2f}"
            )

    target = (
        {"min_steps_per_s": 1_000_000, "min_ratio_vs_loop": 100.0}
        if gpu
        else {"min_ratio_vs_loop": 10.0}
    )
    met = best["steps_per_s"] / base_rate >= target["min_ratio_vs_loop"] and best[
        "steps_per_s"
    ] >= target.get("min_steps_per_s", 0)
    print(
        f"\nbest: {_fmt_rate(best['steps_per_s'])} control steps/s at B={best['B']}, "
        f"{best['steps_per_s'] / base_rate:.1f}× the loop; target {target}: "
        f"{'met' if met else 'NOT met'}"
    )
    out = {
        "machine": info,
        "peaks": peaks,
        "config": {
            "estimator": config.estimator,
            "num_keypoints": config.num_keypoints,
            "num_hypotheses": config.num_hypotheses,
            "substeps": config.substeps,
            "ransac_lo_iterations": config.ransac_lo_iterations,
            "steps_per_chunk": steps,
            "repeats": repeats,
            "quick": quick,
        },
        "baseline": base,
        "engine": rows,
        "best": {"B": best["B"], "steps_per_s": best["steps_per_s"]},
        "ratio_vs_loop": best["steps_per_s"] / base_rate,
        "cost": cost,
        "scaling": scaling,
        "multi_device": multi,
        "target": target,
        "target_met": bool(met),
        "command": " ".join(
            [Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


def _pick(r: dict) -> dict:
    return {k: r[k] for k in ("B", "devices", "steps_per_s", "median_chunk_s")}


if __name__ == "__main__":
    sys.exit(main())
