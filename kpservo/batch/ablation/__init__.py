"""Ablation sweeps over the batch engine: cells, one vmapped run per job, aggregation, plots.

Vocabulary:

- an **axis** is one thing an ablation varies: tracker profile, pixel noise, depth noise,
  outlier rate, dropout rate, gains, RANSAC threshold (all *traced*: SweepParams leaves), or
  plane tilt, keypoint count, hypothesis count (all *static*: they change EngineConfig, so
  shapes, so the compiled program);
- a **cell** is one value per axis, evaluated over ``worlds`` worlds (the same world keys in
  every cell: common random numbers, so cells differ by their axis values, not by the draw);
- a **job** is one Hydra run (one process, one Engine, one compile): its fixed ``cell`` values
  crossed with the lists in ``vmap`` (traced axes only), every (cell, world) pair in the same
  ``Engine.run`` (in chunks of ``max_batch`` worlds). Static axes are swept over jobs by Hydra
  multirun (``cell.num_keypoints=64,128``), and so may traced ones be, to spread jobs over
  processes or cluster nodes.

A job writes ``results.csv`` (a row per world: the cell's axis values, then the engine's
metrics) and ``summary.json`` (a row per cell); ``aggregate(sweep_dir)`` gathers every
``summary.json`` below a directory into ``summary.csv``, ``summary.md`` and the plots.

Success, per world: the identification found (d_t, d_r) = (2, 1) and the TRUE final error is
within the engine's tolerances (``converged``). Rates come with Wilson 95 % intervals.

Modules: ``config`` (schema, cells, EngineConfig, tracker profiles), ``job`` (one job's
vmapped run, summary rows, CSV/JSON), ``report`` (aggregation, tables, plots, Hydra callback).
"""

from kpservo.batch.ablation.config import (
    NOISE_AXES,
    STATIC_AXES,
    TRACED_AXES,
    AblateConf,
    CellConf,
    EngineConf,
    VmapConf,
    WorldConf,
    cell_profile,
    effective_axes,
    engine_config,
    expand_cells,
    load_conf,
    load_profile,
    register_configs,
)
from kpservo.batch.ablation.job import (
    enable_compilation_cache,
    run_job,
    success_mask,
    summarize,
    wilson_interval,
    wilson_overlap,
    write_world_csv,
)
from kpservo.batch.ablation.report import (
    SUMMARY_COLUMNS,
    AggregateCallback,
    aggregate,
    make_plots,
    markdown_table,
    varying_axes,
)

__all__ = [
    "NOISE_AXES",
    "STATIC_AXES",
    "SUMMARY_COLUMNS",
    "TRACED_AXES",
    "AblateConf",
    "AggregateCallback",
    "CellConf",
    "EngineConf",
    "VmapConf",
    "WorldConf",
    "aggregate",
    "cell_profile",
    "effective_axes",
    "enable_compilation_cache",
    "engine_config",
    "expand_cells",
    "load_conf",
    "load_profile",
    "make_plots",
    "markdown_table",
    "register_configs",
    "run_job",
    "success_mask",
    "summarize",
    "varying_axes",
    "wilson_interval",
    "wilson_overlap",
    "write_world_csv",
]
