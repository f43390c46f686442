"""A warm process's first ``Engine.run``: the compilation cache alone against the cache plus
the exported programs (``kpservo.batch.exported``), each start in its own process.

One cold process fills a fresh cache folder (compilation cache and export store), then
``--repeats`` processes of each kind run the same ``Engine.run`` on it:

- baseline, ``cache only``: the persistent compilation cache, programs traced and lowered in
  every process (the engine before the export store);
- ``cache + export``: the exported programs read back, no tracing.

Printed: the median first-``run`` time of each kind (trace, lower, cache load, run), the ratio,
and whether every metric came out identical to the cold process's. JSON to ``--out``.

    python scripts/bench_warm_start.py                    # default EngineConfig, B = 16
    python scripts/bench_warm_start.py --small --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def child(mode: str, cache: str, out: str, small: bool, b: int) -> None:
    import jax
    import numpy as np

    from kpservo.batch import EngineConfig, make_engine
    from kpservo.batch.ablation.job import enable_compilation_cache
    from kpservo.batch.exported import set_export_dir

    enable_compilation_cache(cache)
    if mode == "cache_only":
        set_export_dir(None)
    cfg = EngineConfig()
    if small:
        cfg = EngineConfig(
            num_keypoints=32, num_hypotheses=16, ident_steps=20, servo_steps=10, reference_frames=3
        )
    eng = make_engine(cfg, devices=1)
    keys = jax.random.split(jax.random.key(0), b)
    t0 = time.perf_counter()
    m = eng.run(keys)
    dt = time.perf_counter() - t0
    np.savez(out, seconds=dt, **m)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--worlds", type=int, default=16)
    ap.add_argument("--small", action="store_true", help="a small EngineConfig (fast on a CPU)")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "bench_warm_start.json")
    ap.add_argument("--child", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(*args.child, small=args.small, b=args.worlds)
        return 0
    import numpy as np

    def start(mode: str, cache: str, tmp: str, i: int) -> dict:
        out = os.path.join(tmp, f"{mode}{i}.npz")
        cmd = [sys.executable, __file__, "--worlds", str(args.worlds), "--child", mode, cache, out]
        cmd += ["--small"] if args.small else []
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        with np.load(out) as z:
            return {"process_s": time.perf_counter() - t0, **{k: z[k] for k in z.files}}

    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "cache")
        cold = start("export", cache, tmp, 0)
        print(f"cold (fills the cache and the store): first run {float(cold['seconds']):.1f} s")
        rows = {"cache_only": [], "export": []}
        for i in range(args.repeats):  # interleaved, so that load drifts hit both alike
            for mode in rows:
                rows[mode].append(start(mode, cache, tmp, i + 1))
        same = {
            mode: all(
                np.array_equal(r[k], cold[k], equal_nan=True)
                for r in rs
                for k in cold
                if k not in ("seconds", "process_s")
            )
            for mode, rs in rows.items()
        }
    med = {m: statistics.median(float(r["seconds"]) for r in rs) for m, rs in rows.items()}
    proc = {m: statistics.median(r["process_s"] for r in rs) for m, rs in rows.items()}
    ratio = med["cache_only"] / med["export"]
    import jax

    device = jax.devices()[0].device_kind
    print(f"{device}, B = {args.worlds}, {'small' if args.small else 'default'} EngineConfig, "
          f"median of {args.repeats} warm processes each:")  # fmt: skip
    for mode, label in (("cache_only", "cache only (baseline)"), ("export", "cache + export")):
        print(f"  {label:<22}: first run {med[mode]:6.2f} s, process {proc[mode]:6.2f} s")
    print(f"  ratio {ratio:.2f}x; metrics identical to the cold process's: {same}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "device": device,
        "worlds": args.worlds,
        "small": args.small,
        "repeats": args.repeats,
        "cold_first_run_s": float(cold["seconds"]),
        "first_run_s": med,
        "process_s": proc,
        "ratio": ratio,
        "identical": same,
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
