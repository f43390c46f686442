"""Compile time, run time and kernel count of single pieces of the batch engine, each case in
its own process under its own time limit (so one slow compile leaves the other cases' figures).

A case is ``KIND:ARG:...``:

- ``ransac:SCORING:B``: ``vmap(ransac_kabsch)`` over B problems (N = 128, H = 128, 30 %
  outliers), scoring "fused", "expanded" or "auto";
- ``advance:ESTIMATOR:B:STEPS[:FIELD=VALUE...]``: the engine's servo chunk (``Engine.advance``)
  of STEPS control steps at B worlds (``EngineConfig(estimator=ESTIMATOR, FIELD=VALUE)``);
- ``identify:ESTIMATOR:B[:FIELD=VALUE...]``: the identification rollouts of B worlds
  (``Engine.identify``: 120 exploration steps, the reference passes, the configuration space
  and the input map), timed and traced like ``advance``;
- ``run:ESTIMATOR:B[:FIELD=VALUE...]``: ``Engine.run`` (identification then servo, two
  programs compiled side by side: what the ablation calls per chunk), timed and traced like
  ``advance``;
- ``piece:NAME:ESTIMATOR:B[:FIELD=VALUE...]``: lower and compile ONE program (no run) from
  abstract inputs, to find which part of an entry point compiles slowly: NAME is an entry point
  (``identify``, ``identify_oracle``, ``servo_init``, ``advance1``) or a part of ``servo_init``
  (``init_observe``, ``init_estimate``, ``init_reset``). Reports lower/compile seconds and the
  compiled program's fusion count.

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
        # ``ransac:SCORING:B:traced``: the threshold a per-problem input, as in the engine.
        thr = jnp.full((b,), 0.02) if rest[2:] == ["traced"] else None
        fn = jax.jit(
            jax.vmap(
                lambda k, p, q, v, t: ransac_kabsch(
                    k, p, q, v, num_hypotheses=h, threshold=0.02 if t is None else t,
                    scoring=scoring,
                ),
                in_axes=(0, 0, 0, 0, None if thr is None else 0),
            )
        )  # fmt: skip
        args = (keys, P, Q, valid, thr)
    elif kind == "advance":
        from kpservo.batch import EngineConfig, make_engine, make_params

        estimator, b, steps = rest[0], int(rest[1]), int(rest[2])
        extra = _config_fields(rest[3:], EngineConfig)  # further KEY=VALUE: EngineConfig fields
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
    elif kind in ("identify", "run"):
        from kpservo.batch import EngineConfig, make_engine, make_params

        estimator, b = rest[0], int(rest[1])
        eng = make_engine(
            EngineConfig(estimator=estimator, **_config_fields(rest[2:], EngineConfig)), 1
        )
        keys, params = jax.random.split(jax.random.key(1), b), make_params()
        entry = getattr(eng, kind)  # Engine.identify or Engine.run
        fn, args = (lambda k: entry(k, params)), (keys,)
    elif kind == "piece":
        return out | compile_piece(rest[0], rest[1], int(rest[2]), rest[3:])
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
        many = sorted(busy.items(), key=lambda kv: -kv[1][0])[:40]  # the most launched
        out["most_launched"] = [[name[:80], n, round(us, 1)] for name, (n, us) in many]
    return out


def _config_fields(pairs, config_type) -> dict:
    """``["FIELD=VALUE", ...]`` -> EngineConfig overrides (ints, floats, strings, 0/1 booleans)."""
    extra = {}
    for kv in pairs:
        k, v = kv.split("=")
        kind_ = type(getattr(config_type, k))
        if kind_ is type(None):  # an optional switch (None: follows another field)
            kind_ = bool
        extra[k] = bool(int(v)) if kind_ is bool else kind_(v)
    return extra


def compile_piece(name: str, estimator: str, b: int, pairs) -> dict:
    """Lower + compile one program of B worlds from abstract inputs -> {lower_s, compile_s, ...}."""
    import jax
    import jax.numpy as jnp

    from kpservo.batch import EngineConfig, make_engine
    from kpservo.batch import kernels as kmod
    from kpservo.geometry import Pose

    eng = make_engine(EngineConfig(estimator=estimator, **_config_fields(pairs, EngineConfig)), 1)
    kern, cfg = eng.kernels, eng.config
    keys, params = eng._prepare(jax.random.split(jax.random.key(0), b), None)
    ident = jax.eval_shape(jax.vmap(kern.identify_oracle), keys, params)

    def init_observe(key, ident, params):
        k_start, k_goal, k_sw, k_gobs, k_gr, k_loop = jax.random.split(key, 6)
        T_goal = kern.world.pose_from_q(ident.T_cam_W, kern._draw_joint(k_goal))
        obs0 = kern.observer.init(cfg.num_keypoints, jax.random.wrap_key_data(ident.camera_key))
        return kern.observer.full(k_gobs, params.profile, T_goal, ident.body_points, obs0)[:3]

    def init_estimate(key, ident, params, obs_g):
        eye = Pose(jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32))
        no = jnp.zeros((), bool)
        return kern.estimate(key, ident.P0, ident.valid0, obs_g, params.ransac_threshold_m, eye,
                             no, params.profile.pixel_sigma_px)  # fmt: skip

    def init_reset(key, ident, params):
        state = kern.world.reset(key, qpos=kern._draw_joint(key), T_cam_W=ident.T_cam_W)
        return kmod._pose_error(kern.world.body_pose_cam(state), ident.T_cam_W)

    if name in ("identify", "identify_oracle"):
        fn, args = getattr(kern, name), (keys, params)
    elif name in ("servo_init", "init_observe", "init_reset"):
        fn = {"servo_init": kern.servo_init, "init_observe": init_observe,
              "init_reset": init_reset}[name]  # fmt: skip
        args = (keys, ident, params)
    elif name == "init_estimate":
        obs = jax.eval_shape(jax.vmap(init_observe), keys, ident, params)
        fn, args = init_estimate, (keys, ident, params, obs)
    elif name == "advance1":
        problem, carry = jax.eval_shape(jax.vmap(kern.servo_init), keys, ident, params)
        fn, args = (lambda p, c: kern.advance(p, c, 1)), (problem, carry)
    else:
        raise SystemExit(f"unknown piece {name!r}")
    t0 = time.perf_counter()
    lowered = jax.jit(jax.vmap(fn)).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    text = compiled.as_text() or ""
    ops = (("fusions", "fusion"), ("custom_calls", "custom-call"), ("whiles", "while"))
    counts = {k: text.count(f" {op}(") for k, op in ops}
    return {"lower_s": t1 - t0, "compile_s": t2 - t1, **counts}


def slow_fusion_text(dump: Path, stderr: str) -> str:
    """The optimised-HLO computation of each fusion that XLA's slow-compile alarm names."""
    import re

    names = sorted(set(re.findall(r"\b([A-Za-z_]*fusion[\w.]*\d)", stderr)))
    if not names or not dump.is_dir():
        return ""
    files = sorted(dump.glob("*.txt"), key=lambda f: -f.stat().st_size)
    out = []
    for f in files[:6]:
        hlo = f.read_text()
        for n in names:
            m = re.search(rf"^\s*%?{re.escape(n)} = (.*?) fusion\(.*?calls=%?([\w.\-]+)", hlo, re.M)
            if not m:
                continue
            callee = m.group(2)
            c = re.search(rf"^%?{re.escape(callee)} .*?^}}", hlo, re.M | re.S)
            out.append(f"// {f.name}: {n} -> {m.group(1)[:300]}\n" + (c.group(0) if c else ""))
    return "\n\n".join(out)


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
                # After the pass that names fusions (input_reduce_fusion.N, as the alarm says),
                # which runs before code generation: there even when the compile times out.
                " --xla_dump_hlo_pass_re=" + os.environ.get("DUMP_PASS_RE", "rename")
            )
        t0 = time.perf_counter()
        cmd = [sys.executable, __file__, "--child", case, "--repeats", str(args.repeats)]
        try:
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.limit)
            res = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
            row = json.loads(res[-1][7:]) if res else {"case": case, "error": p.stderr[-2000:]}
            err = p.stderr
        except subprocess.TimeoutExpired as e:
            err = (e.stderr or b"").decode()
            part = [ln for ln in (e.stdout or b"").decode().splitlines() if '"partial"' in ln]
            row = {"case": case, "timed_out_s": args.limit}
            if part:
                row.update(json.loads(part[-1])["partial"])
        # XLA's slow-compile alarms (which fusion, how long) go to stderr: keep them.
        alarms = [ln for ln in err.splitlines() if "slow" in ln.lower() or "took" in ln]
        if alarms:
            row["alarms"] = alarms[-20:]
        row["wall_s"] = time.perf_counter() - t0
        if args.dump and "alarms" in row:
            text = slow_fusion_text(d, "\n".join(row["alarms"]))
            if text:
                (d / "slow_fusions.txt").write_text(text)
                row["slow_fusions_file"] = str(d / "slow_fusions.txt")
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
