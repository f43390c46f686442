"""Consistency of the keypoint-level engine with the pixel-level pipeline.

Both fidelities run the same task on the same kind of world (the T-shape of a conf/world/
config, ``--world``, default tshape_oakd: fovy 35°, slides ±8 cm, hinge ±120°, plane tilt ≤ 30°,
the stereo depth camera; T = 120 excitation steps, ≤ 300 servo steps, paper gains) and are
scored the same way: dims found = (d_t, d_r) == (2, 1), success = dims found and the TRUE final
error ≤ 5 mm and ≤ 1°. The keypoint level uses the tracker profile measured under that world
(conf/profile/, ``scripts/calibrate_profiles.py --world``).

- Pixel level: ``kpservo.pipeline.tshape_run.run_tshape`` on seeds 0..S-1 (rendered RGB-D,
  anchored LK, SIFT goal/start matching; ~1-3 min a seed here). Rows are cached in a JSON-lines
  file, so an interrupted run resumes and the keypoint stage can rerun alone.
- Keypoint level: ``kpservo.batch.Engine`` with a calibrated tracker profile
  (conf/profile/<name>.yaml) over many worlds, (a) drawn from the same distribution of plane
  orientations and (b) with the plane fixed to each pixel seed's orientation ("same worlds":
  the plane angles are static in EngineConfig.world, so (b) compiles one engine per seed and
  is optional).

The two agree when their rates' Wilson 95 % intervals overlap and Fisher's exact test does not
reject equal rates (p > 0.05). Writes results/consistency.json and prints a table.

    python scripts/consistency.py --stage pixel --seeds 8          # slow: run it in background
    python scripts/consistency.py --stage keypoint --worlds 256    # uses the cached pixel rows
    python scripts/consistency.py                                  # both
    python scripts/consistency.py --stage keypoint --seeds 30 \
        --pixel-from results/servo_seeds_tshape_oakd_reprojection.json  # rows of servo_seeds
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

TOL_T_M = 5e-3  # success: true final translation error, metres
TOL_R_DEG = 1.0  # success: true final rotation error, degrees
MAX_STEPS = 300


# ---- pixel level -------------------------------------------------------------------------


def pixel_row(seed: int, world_name: str) -> dict:
    """One end-to-end pixel-level scene (as scripts/servo_seeds.py, without the GT baseline).

    The identification runs first, on its own (as run_tshape would run it), so that its dims
    are known even when the servo stage refuses the identified space (d != 3 gives a
    non-square input map)."""
    from kpservo.pipeline.appconfig import world_config
    from kpservo.pipeline.estimate import PoseEstimatorConfig
    from kpservo.pipeline.identification import IdentificationConfig, run_identification
    from kpservo.pipeline.servo import ServoConfig
    from kpservo.pipeline.tshape_run import run_tshape
    from kpservo.sim.explore import ExploreConfig, explore
    from kpservo.sim.tshape import TShapeWorld

    world = world_config(world_name, seed=seed)
    est = PoseEstimatorConfig()
    ident_cfg = IdentificationConfig(estimator=est, seed=seed)
    tilt, az, yaw = (math.degrees(a) for a in world.plane_angles_rad())
    row = {"seed": seed, "tilt_deg": tilt, "azimuth_deg": az, "yaw_deg": yaw}
    t0 = time.perf_counter()
    try:
        with TShapeWorld(world) as w:
            w.reset(qpos=np.zeros(3))
            commands = explore(seed, w.joint_range, np.zeros(3), ExploreConfig(dt_s=world.dt_s))
            ident, _ = run_identification(w, w, commands, world.dt_s, ident_cfg)
    except ValueError as exc:  # identification gave up (too few keypoints, poses failed)
        return row | {"dims": None, "dims_correct": False, "converged": False,
                      "steps": MAX_STEPS, "final_t_mm": float("nan"),
                      "final_r_deg": float("nan"), "success": False,
                      "error": f"identification: {exc}",
                      "wall_s": time.perf_counter() - t0}  # fmt: skip
    dims = tuple(int(d) for d in ident.dims)
    row |= {"dims": list(dims), "dims_correct": dims == (2, 1),
            "num_keypoints": int(ident.uv0.shape[0])}  # fmt: skip
    try:
        run = run_tshape(world, ident_cfg, ServoConfig(estimator=est, seed=seed),
                         identification=ident, gt_baseline=False)  # fmt: skip
    except ValueError as exc:  # the servo stage refuses the space (e.g. d != number of inputs)
        return row | {"converged": False, "steps": MAX_STEPS, "final_t_mm": float("nan"),
                      "final_r_deg": float("nan"), "success": False, "error": f"servo: {exc}",
                      "wall_s": time.perf_counter() - t0}  # fmt: skip
    et, er = run.final_error["translation_m"], run.final_error["rotation_deg"]
    ok = dims == (2, 1) and et <= TOL_T_M and er <= TOL_R_DEG
    return row | {
        "converged": bool(run.servo.converged),
        "steps": int(run.servo.steps),
        "final_t_mm": 1e3 * et,
        "final_r_deg": er,
        "success": bool(ok),
        "wall_s": time.perf_counter() - t0,
    }


def read_cache(path: Path) -> dict[int, dict]:
    rows = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                rows[int(r["seed"])] = r
    return rows


def run_pixel(seeds: list[int], cache: Path, world_name: str) -> list[dict]:
    cache.parent.mkdir(parents=True, exist_ok=True)
    done = read_cache(cache)
    for s in seeds:
        if s in done:
            continue
        row = pixel_row(s, world_name)
        with cache.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        done[s] = row
        print("pixel", json.dumps(row), flush=True)
    return [done[s] for s in seeds]


# ---- keypoint level ----------------------------------------------------------------------


def engine_config(
    world_name: str,
    world_overrides: dict | None = None,
    *,
    num_keypoints: int,
    num_hypotheses: int,
):
    """The engine set up like the pixel pipeline (reference at q = 0, start/goal within ±0.6 of
    the ranges, T = 120, ≤ 300 steps, 5 mm / 1° success tolerances)."""
    from kpservo.batch import EngineConfig
    from kpservo.pipeline.appconfig import world_config

    world = world_config(world_name, **(world_overrides or {}))
    return EngineConfig(
        world=world, num_keypoints=num_keypoints, num_hypotheses=num_hypotheses,
        ident_steps=120, servo_steps=MAX_STEPS, ident_init_fraction=0.0,
        servo_range_fraction=0.6, tol_t_m=TOL_T_M, tol_r_deg=TOL_R_DEG,
    )  # fmt: skip


def keypoint_rates(cfg, profile, worlds: int, seed: int) -> dict:
    import jax

    from kpservo.batch import make_engine, make_params
    from kpservo.batch.ablation import success_mask

    engine = make_engine(cfg, devices=1)
    keys = jax.random.split(jax.random.key(seed), worlds)
    t0 = time.perf_counter()
    m = engine.run(keys, make_params(profile=profile))
    ok = success_mask(m)
    return {
        "n": worlds,
        "dims_correct": int(np.sum(m["dims_correct"])),
        "success": int(np.sum(ok)),
        "median_final_t_mm": float(1e3 * np.median(m["final_error_translation_m"])),
        "median_final_r_deg": float(np.median(m["final_error_rotation_deg"])),
        "median_steps": float(np.median(m["steps_to_converge"])),
        "wall_s": time.perf_counter() - t0,
    }


# ---- comparison --------------------------------------------------------------------------


def compare(k1: int, n1: int, k2: int, n2: int) -> dict:
    """Two binomial rates: Wilson 95 % intervals, their overlap, Fisher's exact p."""
    from scipy.stats import fisher_exact

    from kpservo.batch.ablation import wilson_overlap

    (lo1, hi1), (lo2, hi2), overlap = wilson_overlap(k1, n1, k2, n2)
    p = float(fisher_exact([[k1, n1 - k1], [k2, n2 - k2]])[1]) if n1 and n2 else float("nan")
    return {
        "pixel": {"k": k1, "n": n1, "rate": k1 / n1 if n1 else float("nan"), "ci95": [lo1, hi1]},
        "keypoint": {
            "k": k2,
            "n": n2,
            "rate": k2 / n2 if n2 else float("nan"),
            "ci95": [lo2, hi2],
        },  # fmt: skip
        "intervals_overlap": overlap,
        "fisher_p": p,
        "agree": bool(overlap and p > 0.05),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--stage", choices=["pixel", "keypoint", "all"], default="all")
    ap.add_argument("--seeds", type=int, default=8, help="pixel-level seeds 0..S-1")
    ap.add_argument("--worlds", type=int, default=256, help="keypoint-level worlds (drawn)")
    ap.add_argument("--same-worlds", type=int, default=0,
                    help="keypoint-level worlds per pixel seed with that seed's plane fixed "
                         "(0: skip; one compile per seed)")  # fmt: skip
    ap.add_argument(
        "--same-seeds",
        default="",
        help="comma-separated pixel seeds for --same-worlds (default: all)",
    )
    ap.add_argument("--world", default="tshape_oakd", help="a conf/world/ config")
    ap.add_argument("--pixel-from", type=Path, nargs="*", default=[],
                    help="servo_seeds JSON files whose rows are the pixel level (instead of "
                    "running it)")  # fmt: skip
    ap.add_argument("--profile", default="lk_anchored", help="conf/profile/<name>.yaml")
    ap.add_argument(
        "--num-keypoints",
        type=int,
        default=256,
        help="the pipeline tracks ~270-560 keypoints per scene",
    )
    ap.add_argument("--num-hypotheses", type=int, default=128)
    ap.add_argument("--key", type=int, default=7, help="seed of the keypoint-level worlds")
    ap.add_argument("--cache", type=Path, default=ROOT / "outputs/consistency/pixel_rows.jsonl")
    ap.add_argument("--out", type=Path, default=ROOT / "results/consistency.json")
    args = ap.parse_args()

    seeds = list(range(args.seeds))
    if args.stage in ("pixel", "all") and not args.pixel_from:
        run_pixel(seeds, args.cache, args.world)
        if args.stage == "pixel":
            return
    cached = read_cache(args.cache) if not args.pixel_from else {}
    for path in args.pixel_from:
        for r in json.loads(path.read_text())["rows"]:
            cached[int(r["seed"])] = r
    pixel = [cached[s] for s in seeds if s in cached]
    if len(pixel) < len(seeds):
        print(f"note: {len(seeds) - len(pixel)} pixel seeds not run yet; using {len(pixel)}")

    from kpservo.batch.ablation import enable_compilation_cache, load_profile
    from kpservo.pipeline.appconfig import world_config

    enable_compilation_cache()
    profile, profile_path = load_profile(args.profile, ROOT / "conf" / "profile")
    cfg = engine_config(
        args.world, num_keypoints=args.num_keypoints, num_hypotheses=args.num_hypotheses
    )
    drawn = keypoint_rates(cfg, profile, args.worlds, args.key)
    same = []
    if args.same_worlds > 0:
        from kpservo.pipeline.appconfig import world_config

        chosen = {int(x) for x in args.same_seeds.split(",") if x.strip()}
        for r in pixel:
            if chosen and r["seed"] not in chosen:
                continue
            tilt, az, yaw = (
                math.degrees(a) for a in world_config(args.world, seed=r["seed"]).plane_angles_rad()
            )
            c = engine_config(
                args.world,
                {"tilt_deg": tilt, "azimuth_deg": az, "yaw_deg": yaw},
                num_keypoints=args.num_keypoints, num_hypotheses=args.num_hypotheses,
            )  # fmt: skip
            kp = keypoint_rates(c, profile, args.same_worlds, 11)
            same.append({"seed": r["seed"], "pixel_success": bool(r["success"]),
                         "pixel_dims": r["dims"], **kp})  # fmt: skip
            print(f"same plane as pixel seed {r['seed']}: {kp}", flush=True)
    n_pix = len(pixel)
    k_dims = sum(bool(r["dims_correct"]) for r in pixel)
    k_succ = sum(bool(r["success"]) for r in pixel)
    result = {
        "what": "keypoint-level engine vs pixel-level pipeline, same task and scoring",
        "command": "python " + " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "date": datetime.date.today().isoformat(),
        "profile": args.profile,
        "profile_file": str(profile_path.relative_to(ROOT)),
        "engine": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "world"},
        "world": {"name": args.world, **dataclasses.asdict(world_config(args.world))},
        "success_tolerance": {"translation_m": TOL_T_M, "rotation_deg": TOL_R_DEG},
        "dims_correct": compare(k_dims, n_pix, drawn["dims_correct"], drawn["n"]),
        "success": compare(k_succ, n_pix, drawn["success"], drawn["n"]),
        "pixel": {
            "n": n_pix,
            "median_final_t_mm": float(np.nanmedian([r["final_t_mm"] for r in pixel])),
            "median_final_r_deg": float(np.nanmedian([r["final_r_deg"] for r in pixel])),
            "median_steps": float(np.median([r["steps"] for r in pixel])),
            "rows": pixel,
        },
        "keypoint": drawn,
        "keypoint_same_worlds": same,
        "machine": {"processor": platform.processor(), "machine": platform.machine()},
    }
    if same:
        # Pooled over the chosen planes, against the pixel runs on those same planes.
        seeds_same = {r["seed"] for r in same}
        pix_same = [r for r in pixel if r["seed"] in seeds_same]
        ks = sum(r["success"] for r in same)
        ns = sum(r["n"] for r in same)
        kd = sum(r["dims_correct"] for r in same)
        result["dims_correct_same_worlds"] = compare(
            sum(bool(r["dims_correct"]) for r in pix_same), len(pix_same), kd, ns
        )
        result["success_same_worlds"] = compare(
            sum(bool(r["success"]) for r in pix_same), len(pix_same), ks, ns
        )
        if args.same_seeds:
            result["same_worlds_note"] = (
                f"planes of pixel seeds {sorted(seeds_same)} only, chosen by hand (e.g. the "
                "pixel-level failures, to ask whether a failure belongs to the plane): a "
                "diagnosis, not an unbiased agreement test"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=float))
    print(format_table(result))


def format_table(r: dict) -> str:
    def fmt(c):
        lo, hi = c["ci95"]
        return f"{c['k']}/{c['n']} = {c['rate']:.2f} [{lo:.2f}, {hi:.2f}]"

    lines = [
        f"| metric | pixel level | keypoint level ({r['profile']}) | Fisher p | agree |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name in ("dims_correct", "success", "dims_correct_same_worlds", "success_same_worlds"):
        if name in r:
            c = r[name]
            lines.append(
                f"| {name} | {fmt(c['pixel'])} | {fmt(c['keypoint'])} | {c['fisher_p']:.2f} | "
                f"{'yes' if c['agree'] else 'NO'} |"
            )
    if "same_worlds_note" in r:
        lines.append(f"(*_same_worlds: {r['same_worlds_note']})")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
