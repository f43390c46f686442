"""XLA:CPU's fusion emitters against its legacy loop emitters on this project's CPU programs.

    python scripts/bench_xla_cpu_flags.py [--repeats 5] [--out results/bench_xla_cpu_flags.json]

``import kpservo`` turns XLA:CPU's fusion emitters off (``--xla_cpu_use_fusion_emitters=false``)
unless ``XLA_FLAGS`` names the option (kpservo/__init__.py). This measures why, each setting in
its own process (the flag is read once, when the first backend starts), on the same inputs:

* ``ransac``: ``ransac_kabsch`` vmapped over 120 frames, 300 points, 128 hypotheses (as the
  segmentation calls it), median of ``--repeats × 4`` calls after a warm-up call;
* ``identify``: ``identify_articulated`` on ``arm_rrr`` seed 0 (120 frames, ~280 keypoints,
  1 % depth noise; ``scripts/bench_identify_chain.py``'s case), median of ``--repeats`` after
  a warm-up call, with the structure found (it must not depend on the flag).

Prints each setting's medians, the ratio fusion emitters / legacy (the baseline is the XLA
default, fusion emitters on), and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

SETTINGS = {"fusion_emitters": "true", "legacy_emitters": "false"}


def _child(repeats: int) -> dict:
    import warnings

    import jax
    import jax.numpy as jnp
    import numpy as np

    from kpservo.geometry.ransac import ransac_kabsch
    from kpservo.identify.articulated import ArticulatedConfig, identify_articulated
    from kpservo.identify.metrics import score_structure
    from kpservo.identify.segment import SegmentConfig
    from kpservo.sim.chain import arm_rrr
    from kpservo.sim.chain_tracks import chain_tracks
    from kpservo.timing import median_time

    warnings.filterwarnings("ignore", category=RuntimeWarning)
    T, N, H = 120, 300, 128
    rng = np.random.default_rng(0)
    X = rng.normal(size=(N, 3)).astype(np.float32)
    Q = (X[None] + 0.002 * rng.normal(size=(T, N, 3))).astype(np.float32)
    valid = rng.random((T, N)) > 0.2
    keys = jax.random.split(jax.random.PRNGKey(0), T)

    @jax.jit
    def fit(keys, Q, valid):
        def one(k, q, v):
            return ransac_kabsch(k, X, q, v, num_hypotheses=H, threshold=0.02)

        return jax.vmap(one)(keys, Q, valid)

    args = (keys, jnp.asarray(Q), jnp.asarray(valid))
    ransac_s, _ = median_time(lambda: jax.block_until_ready(fit(*args)), 4 * repeats)
    res = fit(*args)
    tr = chain_tracks(arm_rrr(), 0, points_per_link=100, depth_sigma_rel=0.01)
    cfg = ArticulatedConfig(segment=SegmentConfig(depth_sigma_rel=0.01), dt_s=tr.dt_s)
    ident_s, ident_times = median_time(
        lambda: identify_articulated(tr.P, tr.visible, tr.U, cfg), repeats
    )
    st = score_structure(identify_articulated(tr.P, tr.visible, tr.U, cfg), tr)
    return {
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "ransac_median_ms": 1e3 * ransac_s,
        "ransac_inliers_sum": int(np.asarray(res.num_inliers).sum()),
        "identify_median_s": ident_s,
        "identify_times_s": ident_times,
        "structure_exact": bool(st["exact"]),
        "joint_types": st["joint_types"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("results/bench_xla_cpu_flags.json"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args.repeats)))
        return
    runs = {}
    for name, value in SETTINGS.items():
        env = dict(os.environ, XLA_FLAGS=f"--xla_cpu_use_fusion_emitters={value}")
        cmd = [sys.executable, __file__, "--child", "--repeats", str(args.repeats)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if out.returncode != 0:
            raise SystemExit(f"{name} run failed:\n{out.stderr[-3000:]}")
        runs[name] = json.loads(out.stdout.strip().splitlines()[-1])
        r = runs[name]
        print(
            f"{name:16s} ransac {r['ransac_median_ms']:7.2f} ms   identify "
            f"{r['identify_median_s']:5.2f} s   exact {r['structure_exact']}"
        )
    base, ours = runs["fusion_emitters"], runs["legacy_emitters"]
    ratios = {
        "ransac": base["ransac_median_ms"] / ours["ransac_median_ms"],
        "identify": base["identify_median_s"] / ours["identify_median_s"],
    }
    print(
        f"speed-up of the legacy emitters (kpservo's default): ransac {ratios['ransac']:.2f}x, "
        f"identify {ratios['identify']:.2f}x; same inliers "
        f"{base['ransac_inliers_sum'] == ours['ransac_inliers_sum']}, same structure "
        f"{base['joint_types'] == ours['joint_types']}"
    )
    result = {
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(),
        },
        "runs": runs,
        "speedup_legacy_over_fusion": ratios,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
