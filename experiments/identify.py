"""Identification stage alone on the simulated T-shape (paper Sec. II-A).

    python experiments/identify.py world.seed=3
    python experiments/servo.py identification=<run dir>/identification.npz   # reuse it

Writes into the Hydra run directory: identification.npz, metrics.json (``identification.*``
keys), fig7_singular_values.png, poses.csv and run.rrd.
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

from kpservo.pipeline import appconfig  # noqa: E402

appconfig.register()
log = logging.getLogger("kpservo.identify")


@hydra.main(version_base=None, config_path="../conf", config_name="identify")
def main(cfg: DictConfig) -> dict:
    from kpservo.pipeline.identification import run_identification
    from kpservo.pipeline.progress import Progress
    from kpservo.pipeline.report import identification_metrics
    from kpservo.sim.explore import explore
    from kpservo.sim.tshape import TShapeWorld
    from kpservo.viz.figures import singular_value_plot

    built = appconfig.build(cfg)
    app, world_cfg = built["app"], built["world"]
    out = Path(HydraConfig.get().runtime.output_dir)
    logger = None
    if app.rerun:
        from kpservo.viz.rerun_log import RerunLogger

        logger = RerunLogger(out / "run.rrd", image_every=app.rerun_image_every)
    with TShapeWorld(world_cfg) as world, Progress(enabled=app.progress) as progress:
        world.reset(qpos=np.zeros(3))
        commands = explore(world_cfg.seed, world.joint_range, np.zeros(3), built["explore"])
        counter = [0]

        def on_frame(frame, u):
            if logger is not None:
                logger.frame("ident_step", counter[0], frame)
            counter[0] += 1

        ident, _ = run_identification(
            world, world, commands, world_cfg.dt_s, built["ident"],
            progress=lambda k, n: progress("identification", k, n), on_frame=on_frame,
        )  # fmt: skip
    if logger is not None:
        logger.close()
    ident.save(out / (app.identify.save or "identification.npz"))
    metrics = {"identification": identification_metrics(ident)}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    singular_value_plot(
        out / "fig7_singular_values.png",
        ident.space.singular_values_t,
        ident.space.singular_values_r,
        app.identify.ratio_threshold,
    )
    with open(out / "poses.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "ok", "num_inliers"] + [f"q{i}" for i in range(6)]
                   + [f"t{i}" for i in range(3)])  # fmt: skip
        for k in range(len(ident.pose_ok)):
            w.writerow([k, int(ident.pose_ok[k]), int(ident.num_inliers[k]), *ident.q[k],
                        *ident.translations[k]])  # fmt: skip
    log.info("dims %s, M cond %.3g; outputs in %s", ident.dims, ident.fit["cond"], out)
    return metrics


if __name__ == "__main__":
    main()
