"""The identification's per-frame pose error by pose estimator, world and seed.

For each world (a conf/world/ config) and seed the excitation sequence is recorded once (K still
frames averaged into I_0, then T = 120 steps) with the true body pose of every frame; then the
identification stage runs on those frames with each estimator (``--refine``: the reprojection
fit, the ray-aware 3-D step, plain KU). Reported per frame against the truth
(``pipeline.tshape_run.identification_pose_errors``): rotation about the plane normal, tilt,
in-plane translation, and the dimensions found, pooled over the seeds (median, p90).

    python scripts/estimator_table.py --worlds tshape_oakd,tshape_correlated,tshape --seeds 5

Writes results/estimator_table.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np

from kpservo.pipeline.appconfig import world_config
from kpservo.pipeline.estimate import REFINE_MODES, PoseEstimatorConfig
from kpservo.pipeline.identification import (
    IdentificationConfig,
    identify_from_frames,
    record_excitation,
)
from kpservo.pipeline.tshape_run import identification_pose_errors
from kpservo.sim.explore import ExploreConfig, explore
from kpservo.sim.tshape import TShapeWorld

REPO = Path(__file__).resolve().parents[1]
KEYS = ("about_normal_deg", "tilt_deg", "in_plane_mm")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--worlds", default="tshape_oakd,tshape_correlated,tshape")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--refine", default=",".join(REFINE_MODES))
    ap.add_argument("--still-frames", type=int, default=IdentificationConfig.still_frames)
    ap.add_argument("--reference-passes", type=int, default=IdentificationConfig.reference_passes)
    ap.add_argument("--out", type=Path, default=REPO / "results" / "estimator_table.json")
    args = ap.parse_args()
    modes = [m for m in args.refine.split(",") if m]
    for m in modes:
        if m not in REFINE_MODES:
            raise SystemExit(f"--refine: unknown mode {m!r} (one of {REFINE_MODES})")

    cells: dict[tuple[str, str], dict] = {}
    t_start = time.perf_counter()
    for wname in [w for w in args.worlds.split(",") if w]:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            wc = world_config(wname, seed=seed)
            with TShapeWorld(wc) as world:
                pts = world.top_face_points(200, seed=1)
                world.reset(qpos=np.zeros(3))
                u = explore(wc.seed, world.joint_range, np.zeros(3), ExploreConfig(dt_s=wc.dt_s))
                truth = []

                def on_frame(_f, _u, world=world, truth=truth):
                    truth.append(world.body_pose_cam())

                frames = record_excitation(
                    world, world, u, wc.dt_s, still_frames=args.still_frames, on_frame=on_frame
                )
            for mode in modes:
                cfg = IdentificationConfig(
                    estimator=PoseEstimatorConfig(refine=mode), seed=seed,
                    still_frames=args.still_frames, reference_passes=args.reference_passes,
                )  # fmt: skip
                cell = cells.setdefault((wname, mode), {k: [] for k in KEYS} | {"dims": []})
                try:
                    ident = identify_from_frames(frames, u, wc.dt_s, cfg)
                except ValueError as exc:
                    cell["dims"].append(f"failed: {exc}")
                    continue
                err = identification_pose_errors(ident, truth, pts)
                for k in KEYS:
                    cell[k] += err[k].tolist()
                cell["dims"].append(list(ident.dims))
                print(
                    f"{wname} seed {seed} {mode}: dims {ident.dims}, "
                    + ", ".join(
                        f"{k} {np.median(err[k]):.3f}/{np.percentile(err[k], 90):.3f}" for k in KEYS
                    ),  # fmt: skip
                    flush=True,
                )
    rows = []
    for (wname, mode), c in cells.items():
        dims_ok = sum(d == [2, 1] for d in c["dims"])
        row = {"world": wname, "refine": mode, "dims_correct": dims_ok, "seeds": len(c["dims"])}
        for k in KEYS:
            v = np.asarray(c[k])
            row[k] = (
                {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))}
                if len(v)
                else None
            )
        rows.append(row)
    lines = [
        "| world | estimator | dims (2, 1) | about normal ° med / p90 | tilt ° med / p90 | "
        "in-plane mm med / p90 |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        cols = [f"{r[k]['median']:.3f} / {r[k]['p90']:.3f}" if r[k] else "—" for k in KEYS]
        lines.append(
            f"| {r['world']} | {r['refine']} | {r['dims_correct']}/{r['seeds']} | "
            + " | ".join(cols)
            + " |"
        )
    table = "\n".join(lines)
    print(table)
    out = {
        "command": "python scripts/estimator_table.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "rows": rows,
        "table_md": table,
        "wall_s": time.perf_counter() - t_start,
        "machine": {"processor": platform.processor(), "node": platform.machine()},
        "estimator_defaults": dataclasses.asdict(PoseEstimatorConfig()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
