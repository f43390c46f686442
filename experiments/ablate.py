"""Ablations on the batch engine: tracker profile, noise, gains, tilt, N, H.

    python experiments/ablate.py                                  # ablation=smoke, one job
    python experiments/ablate.py ablation=paper                   # a multirun sweep (joblib)
    python experiments/ablate.py -m ablation=smoke cell.num_keypoints=32,64
    python experiments/ablate.py --aggregate multirun/ablate/paper/...   # re-aggregate a sweep

A job (one process, one compiled Engine) runs its ``cell`` crossed with the traced axes listed
under ``vmap``, every (cell, world) in one vmapped ``Engine.run``; Hydra multirun spreads jobs
over processes (conf/hydra/launcher/local.yaml: joblib) or a cluster (slurm.yaml,
ray_cluster.yaml; README "Running on a cluster"); ``distributed.enabled=true`` runs one job
over several processes (kpservo.batch.distributed).
Each job writes results.csv (a row per world) and summary.json (a row per cell) into its run
directory; when the run or sweep ends, ``kpservo.batch.ablation.aggregate`` writes summary.csv,
summary.md and the PNG plots into the run / sweep directory. Schema: AblateConf in
kpservo/batch/ablation/config.py (typos and wrong types fail at start-up). Tracker profiles
are read from ``profile_dir`` (default: this app's conf/profile).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from kpservo.batch import ablation, distributed

ablation.register_configs()
log = logging.getLogger("kpservo.ablate")


def _profile_dir(conf: ablation.AblateConf) -> str:
    """``profile_dir`` as given, else the profile/ folder of this app's config directory
    (Hydra's primary config source, ``config_path`` below)."""
    if conf.profile_dir is not None:
        return conf.profile_dir
    for src in HydraConfig.get().runtime.config_sources:
        if src.provider == "main" and src.schema == "file":
            return str(Path(src.path) / "profile")
    raise ValueError("no file config source to find the tracker profiles in: set profile_dir=")


@hydra.main(version_base=None, config_path="../conf", config_name="ablate")
def main(cfg: DictConfig) -> float:
    conf = ablation.load_conf(cfg)
    conf.profile_dir = _profile_dir(conf)
    ablation.enable_compilation_cache(conf.jax_cache_dir)
    out = Path(HydraConfig.get().runtime.output_dir)
    cells = ablation.expand_cells(conf)
    log.info("%s: %d cells x %d worlds -> %s", conf.name, len(cells), conf.worlds, out)
    if conf.distributed.enabled:  # one job over several processes (jax.distributed)
        res = distributed.run_job(conf, out, log=log.info)
    else:
        res = ablation.run_job(conf, out, log=log.info)
    for r in res["cells"]:
        log.info(
            "profile=%s sigma=%.3g px gains=%s: success %.2f [%.2f, %.2f], dims %.2f",
            r["profile"], r["eff_pixel_sigma_px"], r["gains"], r["success_rate"],
            r["success_ci95_low"], r["success_ci95_high"], r["dims_correct_rate"],
        )  # fmt: skip
    return float(sum(r["success_rate"] for r in res["cells"]) / len(res["cells"]))


def _aggregate_cli(argv: list[str]) -> None:
    if len(argv) != 1:
        raise SystemExit("usage: python experiments/ablate.py --aggregate SWEEP_DIR")
    rows = ablation.aggregate(argv[0])
    print(ablation.markdown_table(rows), end="")
    print(f"{len(rows)} cells -> {Path(argv[0]) / 'summary.csv'}, summary.md, plots")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--aggregate":
        _aggregate_cli(sys.argv[2:])
    else:
        main()
