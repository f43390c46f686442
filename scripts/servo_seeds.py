"""Acceptance run of the end-to-end T-shape PBVS over many seeds.

Each seed draws a plane orientation, a start and a goal; the full pixel-level pipeline runs
(identification, SIFT goal/start matching, anchored-LK servo) beside the ground-truth-pose
controller on the same scene, and the identification's per-frame pose error against the truth
(rotation about the plane normal, tilt, in-plane translation) is pooled over the seeds. The
world is one of conf/world/ (its YAML, as the apps read it). With ``--ignore-lens`` the frames
are still rendered through the world's lens but the pipeline is handed the pinhole intrinsics
(``tshape_run.LensIgnored``), as by a user who forgot the lens model. Writes
results/servo_seeds_<world>_<refine>[_nolens].json.

    python scripts/servo_seeds.py --seeds 20                          # world tshape_oakd
    python scripts/servo_seeds.py --seeds 20 --world tshape_correlated
    python scripts/servo_seeds.py --seeds 20 --world tshape           # i.i.d. depth noise
    python scripts/servo_seeds.py --seeds 20 --world tshape_oakd_barrel [--ignore-lens]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from kpservo.pipeline.appconfig import world_config  # noqa: E402
from kpservo.pipeline.estimate import REFINE_MODES, PoseEstimatorConfig  # noqa: E402
from kpservo.pipeline.identification import IdentificationConfig  # noqa: E402
from kpservo.pipeline.servo import ServoConfig  # noqa: E402
from kpservo.pipeline.tshape_run import run_tshape  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ERROR_KEYS = ("about_normal_deg", "tilt_deg", "in_plane_mm", "normal_mm")


def error_table(pooled: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    return {
        k: {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "frames": len(v)}
        for k, v in pooled.items()
        if len(v)
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--world", default="tshape_oakd", help="a conf/world/ config name")
    ap.add_argument("--refine", choices=REFINE_MODES, default=PoseEstimatorConfig.refine)
    ap.add_argument(
        "--reference-passes", type=int, default=IdentificationConfig.reference_passes,
        help="identify.reference_passes (0 for a camera whose depth error has no static part, "
        "e.g. tshape_correlated)",
    )  # fmt: skip
    ap.add_argument(
        "--tol-t-mm", type=float, default=5.0, help="acceptance: true translation error"
    )
    ap.add_argument("--tol-r-deg", type=float, default=1.0, help="acceptance: true rotation error")
    ap.add_argument(
        "--ignore-lens", action="store_true",
        help="render through the world's lens but give the pipeline the pinhole intrinsics",
    )  # fmt: skip
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    rows = []
    pooled = {k: [] for k in ERROR_KEYS}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        world = world_config(args.world, seed=seed)
        est = PoseEstimatorConfig(refine=args.refine)
        t0 = time.perf_counter()
        try:
            run = run_tshape(world, IdentificationConfig(estimator=est, seed=seed,
                                                       reference_passes=args.reference_passes),
                             ServoConfig(estimator=est, seed=seed),
                             ignore_lens=args.ignore_lens)  # fmt: skip
        except (ValueError, RuntimeError) as exc:  # a failed scene is a failed row, not a crash
            row = {"seed": seed, "error": f"{type(exc).__name__}: {exc}", "success": False,
                   "dims_correct": False, "wall_s": time.perf_counter() - t0}  # fmt: skip
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
        dims = run.ident.dims
        err = run.ident_pose_error
        for k in ERROR_KEYS:
            pooled[k] += err[k].tolist()
        ok = (
            run.servo.converged
            and run.final_error["translation_m"] <= args.tol_t_mm * 1e-3
            and run.final_error["rotation_deg"] <= args.tol_r_deg
        )
        row = {
            "seed": seed,
            "dims": list(dims),
            "dims_correct": dims == (2, 1),
            "converged": bool(run.servo.converged),
            "steps": int(run.servo.steps),
            "final_t_mm": 1e3 * run.final_error["translation_m"],
            "final_r_deg": run.final_error["rotation_deg"],
            "success": bool(ok and run.servo.steps <= 300),
            "gt_converged": bool(run.gt_servo.converged),
            "gt_steps": int(run.gt_servo.steps),
            "gt_final_t_mm": 1e3 * run.gt_final_error["translation_m"],
            "gt_final_r_deg": run.gt_final_error["rotation_deg"],
            "median_step_compute_ms": 1e3 * float(np.median(run.servo.log["step_s"])),
            "ident_pose_error": {
                k: {"median": float(np.median(err[k])), "p90": float(np.percentile(err[k], 90))}
                for k in ERROR_KEYS
                if len(err[k])
            },  # fmt: skip
            "wall_s": time.perf_counter() - t0,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    def med(k):
        vals = [r[k] for r in rows if k in r]
        return float(np.median(vals)) if vals else float("nan")

    lens = world_config(args.world).intrinsics().distortion
    summary = {
        "world": args.world,
        "lens": None if lens.is_identity else {"model": lens.model, "coeffs": list(lens.coeffs)},
        "ignore_lens": args.ignore_lens,
        "refine": args.refine,
        "reference_passes": args.reference_passes,
        "seeds": args.seeds,
        "dims_correct": int(sum(r["dims_correct"] for r in rows)),
        "success": int(sum(r["success"] for r in rows)),
        "median_final_t_mm": med("final_t_mm"),
        "median_final_r_deg": med("final_r_deg"),
        "gt_median_final_t_mm": med("gt_final_t_mm"),
        "gt_median_final_r_deg": med("gt_final_r_deg"),
        "median_steps": med("steps"),
        "gt_median_steps": med("gt_steps"),
        "ident_pose_error": error_table(pooled),
        "machine": {"processor": platform.processor(), "node": platform.machine()},
    }
    summary["ratio_t_vs_gt"] = summary["median_final_t_mm"] / max(
        summary["gt_median_final_t_mm"], 1e-9
    )
    summary["ratio_r_vs_gt"] = summary["median_final_r_deg"] / max(
        summary["gt_median_final_r_deg"], 1e-9
    )
    suffix = "_nolens" if args.ignore_lens else ""
    out = args.out or REPO / "results" / f"servo_seeds_{args.world}_{args.refine}{suffix}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"summary": summary, "rows": rows}, indent=2))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
