"""Servo every joint of a chain world at keypoint level after identifying it, over seeds.

    python scripts/servo_chains.py --world arm_rrr|arm_rpr|random [--seeds 10] [--first-seed 0]
        [--out results/servo_chains_<world>.json]

Per seed ``pipeline.chain_run.run_chain`` (its docstring: tracks, identification, the three
servos ``keypoints``, ``truth_model`` and ``oracle`` from the same start to the same goal).
Steps: control steps to the controller's convergence (median over the converged runs). Every
case is written as it finishes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from kpservo.control.chain_servo import ChainServoConfig
from kpservo.pipeline.chain_run import SERVO_KINDS, WORLDS, ChainRunConfig, run_chain


def _summary(cases: list[dict]) -> dict:
    out = {"cases": len(cases), "structure_exact": sum(c["structure"]["exact"] for c in cases)}
    for kind in SERVO_KINDS:
        runs = [c[kind] for c in cases]
        steps = [r["steps"] for r in runs if r["converged"]]
        out[kind] = {
            "converged": sum(r["converged"] for r in runs),
            "strict": sum(r["strict"] for r in runs),
            "cns": sum(r["cns"] for r in runs),
            "median_steps": float(np.median(steps)) if steps else None,
            "median_max_err_t_mm": _med([max(r["err_t_mm"]) for r in runs if "err_t_mm" in r]),
            "median_max_err_r_deg": _med([max(r["err_r_deg"]) for r in runs if "err_r_deg" in r]),
        }
    return out


def _med(v):
    return float(np.median(v)) if v else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", choices=sorted(WORLDS), default="arm_rrr")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out_path = args.out or Path(f"results/servo_chains_{args.world}.json")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    rc = ChainRunConfig()
    out = {"world": args.world, "run": dataclasses.asdict(rc),
           "config": dataclasses.asdict(ChainServoConfig()), "cases": []}  # fmt: skip
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        c = run_chain(WORLDS[args.world](seed), seed, rc).summary
        out["cases"].append(c)
        out["summary"] = _summary(out["cases"])
        out_path.write_text(json.dumps(out, indent=1))
        k, t, o = c["keypoints"], c["truth_model"], c["oracle"]
        print(f"seed {seed}: structure {c['structure']['exact']} "
              f"{c['structure'].get('found_types')} | keypoints "
              f"{k['status']} {k.get('steps')} strict {k['strict']} cns {k['cns']} | truth "
              f"model {t['status']} {t.get('steps')} {t['strict']} | oracle {o['status']} "
              f"{o.get('steps')} {o['strict']}", flush=True)  # fmt: skip
    _table(out["summary"])


def _table(s: dict) -> None:
    print(f"{s['cases']} cases, structure exact {s['structure_exact']}")
    head = ("servo", "conv", "strict", "cns", "steps", "mm", "deg")
    print(f"{head[0]:12s} " + " ".join(f"{h:>6s}" for h in head[1:]))
    for kind in SERVO_KINDS:
        r = s[kind]
        fmt = lambda v, f: "—" if v is None else format(v, f)  # noqa: E731
        print(f"{kind:12s} {r['converged']:>5d} {r['strict']:>6d} {r['cns']:>4d} "
              f"{fmt(r['median_steps'], '6.0f')} {fmt(r['median_max_err_t_mm'], '6.2f')} "
              f"{fmt(r['median_max_err_r_deg'], '6.2f')}")  # fmt: skip


if __name__ == "__main__":
    main()
