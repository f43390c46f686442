"""Two ablation runs of the same cells side by side (e.g. the GPU run at the CPU-sized settings
against the CPU run, same seeds): per cell the success rates' Wilson 95 % intervals and
whether they overlap, and per world whether the outcome is the same.

    python scripts/compare_ablations.py results/ablation_paper_cpu64 \\
        results/gpu/h100_2026-12-22/ablation_paper_cpusize --out results/ablation_cpu_vs_gpu.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kpservo.batch.ablation.compare import compare_runs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_a", type=Path)
    ap.add_argument("run_b", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    res = compare_runs(args.run_a, args.run_b)
    print(f"{'profile':<14} {'sigma':>6} {'gains':<6} {'A':>9} {'B':>9} overlap")
    for c in res["cells"]:
        a = f"{c['a_successes']}/{c['a_worlds']}"
        b = f"{c['b_successes']}/{c['b_worlds']}"
        print(f"{c['profile']:<14} {c['pixel_sigma_px']:>6} {c['gains']:<6} {a:>9} {b:>9} "
              f"{'yes' if c['overlap'] else 'NO'}")  # fmt: skip
    n = len(res["cells"])
    print(f"\nWilson 95 % intervals overlap in {res['cells_overlapping']}/{n} cells")
    if res["worlds"]:
        w = res["worlds"]
        print(f"same success in {w['same_success']}/{w['pairs']} worlds, same dims in "
              f"{w['same_dims_correct']}/{w['pairs']}")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0 if res["cells_overlapping"] == n else 1


if __name__ == "__main__":
    raise SystemExit(main())
