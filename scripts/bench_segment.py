"""Time rigid-group segmentation of a 3-link chain, 120 frames × 300 keypoints (CPU).

    python scripts/bench_segment.py [--repeats 5] [--out results/bench_segment.json]

Median wall time of ``segment_rigid_groups`` over repeats after one warm-up call (which
compiles the RANSAC-KU kernel), the machine's load average beside it, and the segmentation's
adjusted Rand index on the same sequence. The acceptance asks for ≤ 5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from kpservo.identify.chains import make_chain
from kpservo.identify.segment import adjusted_rand_index, segment_rigid_groups


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/bench_segment.json"))
    args = ap.parse_args()
    chain = make_chain(
        np.random.default_rng(args.seed), num_links=3, num_frames=120, num_points=300
    )
    load_before = os.getloadavg()
    seg = segment_rigid_groups(chain.P, chain.visible)  # warm-up: compiles
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        seg = segment_rigid_groups(chain.P, chain.visible)
        times.append(time.perf_counter() - t0)
    out = {
        "case": "3 links + background, 120 frames x 300 keypoints, 2 % depth noise, 5 % outliers",
        "median_s": float(np.median(times)),
        "times_s": times,
        "acceptance_s": 5.0,
        "num_groups": int(seg.num_groups),
        "true_groups": int(chain.R.shape[0]),
        "ari": adjusted_rand_index(chain.labels, seg.labels),
        "load_avg_before": load_before,
        "load_avg_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "machine": platform.platform(),
    }
    print(f"segment 120x300: median {out['median_s']:.2f} s over {args.repeats} (limit 5 s); "
          f"groups {out['num_groups']}/{out['true_groups']}, ARI {out['ari']:.3f}; "
          f"load {load_before[0]:.1f} -> {out['load_avg_after'][0]:.1f}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
