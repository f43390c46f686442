"""Where one closed-loop control step of the batch engine spends its time: a per-kernel table.

For each B in ``--batches``: compile ``Engine.advance`` for ``--steps`` steps, time it (median
of ``--repeats``), then run one more chunk under ``jax.profiler.trace`` and read the device
events of the trace (``jax.profiler.ProfileData``): kernels per step, busy time per step, and
the kernels that take the most of it. Also writes the optimised HLO of a one-step chunk
(``--hlo-dir``) and its op counts (fusions, library calls, while loops), and, with
``--dump-metrics FILE``, the per-world metrics of a fixed-seed ``Engine.run`` (for comparing
two versions of the engine on the same seeds, e.g. today's and a branch's).

    python scripts/profile_step.py --batches 1,256,16384 --out results/profile_step.json

Only the engine's public API is used, so the script runs against any checkout of kpservo.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.batch import EngineConfig, make_engine, make_params  # noqa: E402
from kpservo.batch.profiling import device_events, hlo_counts  # noqa: E402


def _tile(tree, b: int):
    def leaf(x):
        x = np.asarray(x)
        reps = -(-b // x.shape[0])
        return jax.numpy.asarray(np.concatenate([x] * reps)[:b])

    return jax.tree_util.tree_map(leaf, tree)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="1,256,16384")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--top", type=int, default=25, help="kernels listed per B")
    ap.add_argument("--hlo-dir", type=Path, default=None)
    ap.add_argument("--dump-metrics", type=Path, default=None)
    ap.add_argument("--label", default="")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    config = EngineConfig()
    params = make_params()
    eng = make_engine(config, devices=1)
    ident0 = eng.identify_oracle(jax.random.split(jax.random.key(1), 64), params)
    report = {"label": args.label, "device": jax.devices()[0].device_kind, "rows": []}
    print(f"[{args.label}] {report['device']}, N={config.num_keypoints} H={config.num_hypotheses}")
    for b in [int(x) for x in args.batches.split(",")]:
        ident = _tile(ident0, b)
        keys = jax.random.split(jax.random.key(2), b)
        problem, carry = eng.servo_init(keys, ident, params)
        t0 = time.perf_counter()
        carry = eng.advance(problem, carry, args.steps)
        jax.block_until_ready(carry)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            carry = eng.advance(problem, carry, args.steps)
            jax.block_until_ready(carry)
            ts.append(time.perf_counter() - t0)
        t = statistics.median(ts)
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                carry = eng.advance(problem, carry, args.steps)
                jax.block_until_ready(carry)
            events = device_events(d)
        busy = collections.defaultdict(float)
        count = collections.Counter()
        for name, us in events:
            busy[name] += us
            count[name] += 1
        total_us = sum(busy.values())
        row = {
            "B": b,
            "steps": args.steps,
            "median_chunk_s": t,
            "first_call_s": first,
            "steps_per_s": b * args.steps / t,
            "us_per_step_wall": 1e6 * t / args.steps,
            "kernels_per_step": len(events) / args.steps,
            "device_busy_us_per_step": total_us / args.steps,
            "top": [
                {
                    "name": n[:120],
                    "us_per_step": busy[n] / args.steps,
                    "calls_per_step": count[n] / args.steps,
                }
                for n in sorted(busy, key=busy.get, reverse=True)[: args.top]
            ],  # fmt: skip
        }
        report["rows"].append(row)
        print(
            f"B={b:>6}: {row['steps_per_s'] / 1e3:10.1f} k steps/s, "
            f"wall {row['us_per_step_wall']:8.1f} us/step, "
            f"device busy {row['device_busy_us_per_step']:8.1f} us/step, "
            f"{row['kernels_per_step']:.1f} kernels/step, first call {first:.1f} s"
        )
        for k in row["top"][:12]:
            print(f"    {k['us_per_step']:9.2f} us  x{k['calls_per_step']:<5.1f} {k['name'][:90]}")
    # The optimised program of a one-step chunk at the last B.
    fn = eng._jit.get(("advance", 1))
    one = eng.advance(problem, carry, 1)
    fn = eng._jit[("advance", 1)]
    text = fn.lower(problem, one).compile().as_text()
    report["hlo_one_step"] = hlo_counts(text)
    print("one-step program:", report["hlo_one_step"])
    if args.hlo_dir:
        args.hlo_dir.mkdir(parents=True, exist_ok=True)
        (args.hlo_dir / f"advance1_{args.label or 'hlo'}.txt").write_text(text)
    if args.dump_metrics:
        cfg = EngineConfig(servo_steps=100)
        e2 = make_engine(cfg, devices=1)
        t0 = time.perf_counter()
        m = e2.run(jax.random.split(jax.random.key(11), 256), make_params(pixel_sigma_px=1.0))
        report["run_256_s"] = time.perf_counter() - t0
        np.savez(args.dump_metrics, **{k: np.asarray(v) for k, v in m.items()})
        print(f"Engine.run B=256 (compile included) {report['run_256_s']:.1f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
