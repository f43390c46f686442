"""The fault table: every fault case over many seeds on the T-shape world and the RVR+ twin.

    python scripts/fault_table.py [--seeds 20] [--worlds tshape,twin]
                                  [--out results/fault_table.json]

For each world and seed, one scene is identified and every case of
``kpservo.pipeline.faultbench.fault_cases`` servos it from the same start with the fault
injected at control step 8 (see that module for what each case does and what "ok" means).
Prints a Markdown table (one row per world and case: what the loop did, how many runs
converged afterwards, command audit, robot stopped, recording readable) and writes all rows
as JSON. Exit status 1 if any row is not green.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]

import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from kpservo.pipeline.faultbench import fault_cases, run_case, tshape_scene, twin_scene  # noqa: E402

WORLD_NAMES = {"tshape": "T-shape", "twin": "RVR+ twin"}


def scenes(world: str, seed: int):
    """(context manager world, scene factory) of one seed."""
    if world == "tshape":
        from kpservo.sim.tshape import TShapeConfig, TShapeWorld

        cfg = TShapeConfig(seed=seed, fovy_deg=35.0, slide_range_m=0.08, hinge_range_deg=120.0)
        return TShapeWorld(cfg), tshape_scene
    from kpservo.sim.rvr import RVRTwin, RVRTwinConfig

    return RVRTwin(RVRTwinConfig(seed=seed)), twin_scene


def what_it_did(rows: list[dict], recoverable: bool) -> str:
    """A short description of the loop's behaviour over the rows of one case."""
    n = len(rows)
    if not recoverable:
        statuses = sorted({r["status"].split(":")[0] for r in rows})
        rec = sum(bool(r.get("recording_ok")) for r in rows)
        return (f"stopped the robot, ended {'/'.join(statuses)}; recording closed and readable "
                f"{rec}/{n}; restarted")  # fmt: skip
    held = np.median([r["held_steps"] for r in rows])
    reacq = np.median([r["reacquired"] for r in rows])
    parts = []
    if held > 0:
        parts.append(f"held zero {held:g} steps (median), then resumed")
    if reacq > 0:
        parts.append(f"re-acquired against I_0 {reacq:g}× (median)")
    if not parts:
        frac = np.mean([r["held_steps"] > 0 or r["reacquired"] > 0 for r in rows])
        parts.append("tracked through, pose stayed trusted"
                     + (f" (held/re-acquired in {frac:.0%} of runs)" if frac else ""))  # fmt: skip
    return "; ".join(parts)


def table(rows: list[dict]) -> str:
    cases = {c.name: c for c in fault_cases()}
    out = [
        "| world | fault | what the loop did | converged afterwards | commands finite, in limits | "
        "zero while held | robot stopped | green |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for world in dict.fromkeys(r["world"] for r in rows):
        for name, case in cases.items():
            rs = [r for r in rows if r["world"] == world and r["case"] == name]
            if not rs:
                continue
            n = len(rs)
            conv = sum(r["converged"] for r in rs)
            viol = sum(r["violations"] for r in rs)
            cmds = sum(r["commands"] for r in rs)
            out.append(
                f"| {WORLD_NAMES[world]} | {name} | {what_it_did(rs, case.recoverable)} | "
                f"{conv}/{n} | {cmds - viol}/{cmds} | {sum(r['zero_while_held'] for r in rs)}/{n}"
                f" | {sum(r['stopped'] for r in rs)}/{n} | "
                f"{'yes' if all(r['ok'] for r in rs) else 'NO'} |"
            )
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--worlds", default="tshape,twin")
    p.add_argument("--out", type=Path, default=REPO / "results" / "fault_table.json")
    a = p.parse_args(argv)
    worlds = [w.strip() for w in a.worlds.split(",") if w.strip()]
    for w in worlds:
        if w not in WORLD_NAMES:
            p.error(f"unknown world {w!r}; choose from {sorted(WORLD_NAMES)}")
    if a.seeds < 1:
        p.error("--seeds must be >= 1")
    cases = fault_cases()
    rows: list[dict] = []
    t0 = time.perf_counter()
    bar = tqdm(total=len(worlds) * a.seeds * len(cases), desc="fault runs", unit="run")
    for world in worlds:
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            w, make = scenes(world, seed)
            with w:
                try:
                    scene = make(seed, w)
                except Exception as e:  # noqa: BLE001 - a scene that cannot be set up is a row too
                    rows += [{"world": world, "seed": seed, "case": c.name, "ok": False,
                              "setup_error": f"{type(e).__name__}: {e}", "converged": False,
                              "violations": 0, "commands": 0, "zero_while_held": False,
                              "stopped": False, "held_steps": 0, "reacquired": 0,
                              "status": "setup failed"} for c in cases]  # fmt: skip
                    bar.update(len(cases))
                    continue
                for case in cases:
                    row = run_case(scene, case, seed=seed)
                    row["world"] = world
                    rows.append(row)
                    bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0
    md = table(rows)
    print(md)
    green = all(r["ok"] for r in rows)
    print(f"\n{len(rows)} runs in {wall / 60:.1f} min; all green: {green}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"wall_s": wall, "seeds": a.seeds, "all_green": green, "table_markdown": md,
           "rows": rows}  # fmt: skip
    a.out.write_text(json.dumps(doc, indent=1, default=str))
    print(f"-> {a.out}")
    return 0 if green else 1


if __name__ == "__main__":
    sys.exit(main())
