"""An unknown serial chain: find its links, joints and configuration from keypoint tracks, then
servo every joint to a goal configuration (keypoint level: ``kpservo.pipeline.chain_run``).

    python experiments/servo_chain.py                        # arm_rrr, seed 0
    python experiments/servo_chain.py world=arm_rpr world.seed=3
    python experiments/servo_chain.py world=random world.seed=11 observe.depth_sigma_rel=0.02

Writes into the Hydra run directory: metrics.json (``structure``: exact, joint_types,
found_types, axis_angle_error_deg and axis_line_distance_m per true joint, ari, ...;
``identification``; ``servo`` (the identified model), ``truth_model_servo`` and
``oracle_servo``; keys in docs/architecture.md), steps.csv (the servo's per-step q and error),
tree.png (the discovered tree beside the true one) and run.rrd (keypoints coloured by group,
estimated joint axes beside the true ones).
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from kpservo.pipeline import chain_appconfig

chain_appconfig.register()
log = logging.getLogger("kpservo.servo_chain")


def _steps_csv(path: Path, steps_log: dict) -> None:
    keys = [k for k, v in steps_log.items() if np.ndim(v) >= 1 and len(v)]
    if not keys:
        return
    cols, rows = [], len(steps_log[keys[0]])
    for k in keys:
        v = np.asarray(steps_log[k], float).reshape(rows, -1)
        cols += [(f"{k}_{i}" if v.shape[1] > 1 else k, v[:, i]) for i in range(v.shape[1])]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step"] + [c for c, _ in cols])
        for r in range(rows):
            w.writerow([r] + [f"{c[r]:.6g}" for _, c in cols])


@hydra.main(version_base=None, config_path="../conf/chain", config_name="servo_chain")
def main(cfg: DictConfig) -> dict:
    from kpservo.pipeline.chain_run import run_chain
    from kpservo.pipeline.progress import Progress
    from kpservo.viz.chain_figures import log_chain_rerun, tree_figure

    built = chain_appconfig.build(cfg)
    app = built["app"]
    out = Path(HydraConfig.get().runtime.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    with Progress(enabled=app.progress) as progress:
        run = run_chain(built["world"], app.world.seed, built["run"], built["servo"],
                        progress=progress)  # fmt: skip
    s = run.summary
    metrics = {
        "world": {
            "name": app.world.name,
            "seed": app.world.seed,
            "chain": run.config.name,
            "joint_types": list(run.config.joint_types),
        },  # fmt: skip
        "structure": s["structure"],
        "identification": s["identification"],
        "q_start": s["q_start"],
        "q_goal": s["q_goal"],
        "servo": s["keypoints"],
    }
    for kind in ("truth_model", "oracle"):
        if kind in s:
            metrics[f"{kind}_servo"] = s[kind]
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    if "keypoints" in run.logs:
        _steps_csv(out / "steps.csv", run.logs["keypoints"])
    if run.model is not None:
        tree_figure(out / "tree.png", run.model, s["structure"],
                    title=f"{run.config.name}, seed {app.world.seed}")  # fmt: skip
        if app.rerun:
            log_chain_rerun(out / "run.rrd", run.tracks, run.model, s["structure"])
    st, sv = s["structure"], s["keypoints"]
    log.info("structure exact %s: %s (true %s), ARI %s", st["exact"], st.get("found_types"),
             st["joint_types"], st.get("ari"))  # fmt: skip
    log.info("servo: %s in %s steps, strict %s, CNS %s; outputs in %s", sv["status"],
             sv.get("steps"), sv["strict"], sv["cns"], out)  # fmt: skip
    return metrics


if __name__ == "__main__":
    main()
