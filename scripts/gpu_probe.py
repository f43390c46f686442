"""Compile time, run time and kernel count of single pieces of the batch engine, each case in
its own process under its own time limit (so one slow compile leaves the other cases' figures).

A case is ``KIND:ARG:...``:

- ``ransac:SCORING:B``: ``vmap(ransac_kabsch)`` over B problems (N = 128, H = 128, 30 %
  outliers), scoring "fused", "expanded" or "auto";
- ``advance:ESTIMATOR:B:STEPS[:FIELD=VALUE...]``: the engine's servo chunk (``Engine.advance``)
  of STEPS control steps at B worlds (``EngineConfig(estimator=ESTIMATOR, FIELD=VALUE)``).

For each: first call (trace + compile + run) in seconds, median of ``--repeats`` runs after it,
device kernels per call (``jax.profiler`` trace) and, with ``--dump DIR``, XLA's optimised HLO
of the case (``--xla_dump_to``; written before code generation, so it is there even when the
compile runs past the limit).

    python scripts/gpu_probe.py --limit 90 ransac:fused:4096 ransac:expanded:4096 \\
        advance:ku:4096:1 --out results/gpu_probe.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_case(case: str, repeats: int) -> dict:
    """Runs in the child process: one case -> its figures."""
    import jax
    import jax.numpy as jnp

    from kpservo.batch.profiling import traced_kernels

    kind, *rest = case.split(":")
    out: dict = {"case": case, "device": jax.devices()[0].device_kind}
    if kind == "ransac":
        from kpservo.geometry.ransac import ransac_kabsch

        scoring, b = rest[0], int(rest[1])
        n, h = 128, 128
        k1, k2, k3, k4 = jax.random.split(jax.random.key(0), 4)
        P = jax.random.uniform(k1, (b, n, 3), minval=-0.2, maxval=0.2) + jnp.array([0, 0, 1.0])
        ang = jax.random.uniform(k2, (b,), maxval=0.5)
        c, s = jnp.cos(ang), jnp.sin(ang)
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        R = jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1),
                       jnp.stack([zero, zero, one], -1)], -2)  # fmt: skip
        Q = jnp.einsum("bij,bnj->bni", R, P) + 0.01
        out_mask = jax.random.uniform(k3, (b, n)) < 0.3
        Q = jnp.where(out_mask[..., None], Q + 0.1, Q)
        valid = jnp.ones((b, n), bool)
        keys = jax.random.split(k4, b)
        fn = jax.jit(
            jax.vmap(
                lambda k, p, q, v: ransac_kabsch(
                    k, p, q, v, num_hypotheses=h, threshold=0.02, scoring=scoring
                )
            )
        )
        args = (keys, P, Q, valid)
    elif kind == "advance":
        from kpservo.batch import EngineConfig, make_engine, make_params

        estimator, b, steps = rest[0], int(rest[1]), int(rest[2])
        # Further fields KEY=VALUE set EngineConfig fields (ints and 0/1 for booleans).
        extra = {}
        for kv in rest[3:]:
            k, v = kv.split("=")
            kind_ = type(getattr(EngineConfig, k))
            extra[k] = bool(int(v)) if kind_ is bool else kind_(v)
        t_setup = time.perf_counter()
        eng = make_engine(EngineConfig(estimator=estimator, **extra), devices=1)
        params = make_params()
        ident0 = eng.identify_oracle(jax.random.split(jax.random.key(1), min(b, 64)), params)
        reps = -(-b // min(b, 64))
        ident = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * reps)[:b], ident0)
        problem, carry = eng.servo_init(jax.random.split(jax.random.key(2), b), ident, params)
        jax.block_until_ready(carry)
        out["setup_s"] = time.perf_counter() - t_setup  # identify_oracle + servo_init compiles
        state = {"carry": carry}

        def fn(problem):
            state["carry"] = eng.advance(problem, state["carry"], steps)
            return state["carry"]

        args = (problem,)
        out["steps"] = steps
    else:
        raise SystemExit(f"unknown case kind {kind!r} in {case!r}")
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    out["first_call_s"] = time.perf_counter() - t0
    print(json.dumps({"partial": out}), flush=True)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    out["median_s"] = statistics.median(ts)
    if jax.default_backend() != "cpu":
        ev = traced_kernels(fn, *args)
        out["kernels"], out["device_busy_us"] = len(ev), sum(us for _, us in ev)
        busy: dict = {}
        for name, us in ev:
            n, tot = busy.get(name, (0, 0.0))
            busy[name] = (n + 1, tot + us)
        top = sorted(busy.items(), key=lambda kv: -kv[1][1])[:15]
        out["top"] = [[name[:80], n, round(us, 1)] for name, (n, us) in top]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cases", nargs="*")
    ap.add_argument("--limit", type=float, default=120.0, help="seconds per case")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dump", type=Path, default=None, help="XLA dump folder (one per case)")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "gpu_probe.json")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(run_case(args.child, args.repeats)), flush=True)
        return 0
    rows = []
    for case in args.cases:
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "disable")
        if args.dump:
            d = args.dump / case.replace(":", "_")
            d.mkdir(parents=True, exist_ok=True)
            env["XLA_FLAGS"] = (
                env.get("XLA_FLAGS", "") + f" --xla_dump_to={d} --xla_dump_hlo_as_text"
                " --xla_dump_hlo_pass_re=^$"
            )
        t0 = time.perf_counter()
        cmd = [sys.executable, __file__, "--child", case, "--repeats", str(args.repeats)]
        try:
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.limit)
            res = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
            row = json.loads(res[-1][7:]) if res else {"case": case, "error": p.stderr[-2000:]}
        except subprocess.TimeoutExpired as e:
            part = [ln for ln in (e.stdout or b"").decode().splitlines() if '"partial"' in ln]
            row = {"case": case, "timed_out_s": args.limit}
            # XLA's slow-compile alarm (which fusion) goes to stderr: keep its end.
            row["stderr_tail"] = (e.stderr or b"").decode()[-1500:]
            if part:
                row.update(json.loads(part[-1])["partial"])
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
