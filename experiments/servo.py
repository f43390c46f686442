"""PBVS on the simulated T-shape: identification, then servo to a goal image (paper Sec. III-A).

    python experiments/servo.py                       # the default scene, end to end
    python experiments/servo.py world.seed=7 matcher=xfeat controller.kp=0.3
    python experiments/servo.py identification=outputs/identify/.../identification.npz

Writes into the Hydra run directory: metrics.json (keys documented in docs/architecture.md),
steps.csv, fig5_servo_error.png, fig7_singular_values.png, identification.npz and run.rrd.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from kpservo.pipeline import appconfig  # noqa: E402

appconfig.register()
log = logging.getLogger("kpservo.servo")


@hydra.main(version_base=None, config_path="../conf", config_name="servo")
def main(cfg: DictConfig) -> dict:
    from kpservo.pipeline.progress import Progress
    from kpservo.pipeline.report import write_run
    from kpservo.pipeline.tshape_run import run_tshape

    built = appconfig.build(cfg)
    app = built["app"]
    out = Path(HydraConfig.get().runtime.output_dir)
    logger = None
    if app.rerun:
        from kpservo.viz.rerun_log import RerunLogger

        logger = RerunLogger(out / "run.rrd", image_every=app.rerun_image_every)
    with Progress(enabled=app.progress) as progress:
        run = run_tshape(
            built["world"], built["ident"], built["servo"], explore_cfg=built["explore"],
            scene_cfg=built["scene"], identification=app.identification,
            gt_baseline=app.gt_baseline, logger=logger, progress=progress,
        )  # fmt: skip
    if logger is not None:
        logger.close()
    if app.identification is None and app.identify.save:
        run.ident.save(out / app.identify.save)
    metrics = write_run(run, out)
    log.info(
        "metrics: %s",
        json.dumps(
            {k: metrics[k] for k in ("servo",) + (("gt_servo",) if "gt_servo" in metrics else ())}
        ),
    )
    log.info("dims found: %s; outputs in %s", metrics["identification"]["dims"], out)
    return metrics


if __name__ == "__main__":
    main()
