"""Tables I–II and Figs. 6–7 of the paper (Section III-B) over a set of RVR+ recordings.

    python experiments/rvr_analysis.py                      # source=sim: 5 + 5 on the twin
    python experiments/rvr_analysis.py source=recordings \
        'recordings=[runs/rvr/record-translation-1/recording,runs/rvr/record-rotation-1/recording]'
    python experiments/rvr_analysis.py methods=[lk] sim.per_kind=1      # quick look

Per method (XFeat+RotRef with M = 12 rotated references, LK, SIFT) and recording: tracking
quality n̄_in/(1 + r̄_in), mean RANSAC inliers, σ1/σ2 of the 3×T translations and axis-angles,
the active DoF and the rank-1 verdict (kpservo.pipeline.rvr.analyse_sequence). ``source=sim``
first records the sequences on the MuJoCo twin with kpservo.hardware.recording, so real and
simulated recordings go through the same reader.

Writes into the Hydra run directory: metrics.json, tables.md, fig6_trajectories.png,
fig7_svd.png, fig7_ratios_all.png (and recordings/ with keep_recordings=true).

metrics.json keys:
  results[method][sequence]: sigma_ratio (σ1/σ2 on the active DoF), active_dof
      ("translation"/"rotation"), rank1, sigma_ratio_t, sigma_ratio_r, singular values,
      tracking_quality, mean_inliers (per frame), mean_residual_px, pose_ok_fraction,
      final_translation_m, total_rotation_deg (cumulative, unwrapped), seconds;
      with true_travel_m / true_rotation_deg and their errors on the twin.
  sequences[sequence]: kind, path, frames, truth (twin only).
  tables[kind][method]: ranges (min, max) of quality, inliers and σ1/σ2; rank1_count, count.
  acceptance[method][kind]: sequences with active_dof == kind and σ1/σ2 > threshold, of n;
      pass = at least ``acceptance_min`` of them.
  config, timings_s, machine.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import platform
import tempfile
import time
from dataclasses import field
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from kpservo.geometry.ransac import DEFAULT_THRESHOLD_M

log = logging.getLogger("kpservo.rvr_analysis")


@dataclasses.dataclass
class SimConf:
    per_kind: int = 5  # sequences of each kind (paper: 5)
    seed: int = 0  # start poses, noise streams, textures
    translation_steps: int = 16  # T of a straight drive (paper: 16)
    rotation_steps: int = 36  # T of a turn in place (paper: 36)
    linear_m_s: float = 0.3  # straight-drive speed, m/s
    turns: float = 1.05  # turns over a rotation sequence ("slightly more than one")
    heading_spread_deg: float = 15.0  # translation start headings within ±this
    position_spread_m: float = 0.05  # start positions within ±this of centred
    velocity_noise_rel: float = 0.02  # the twin's multiplicative command noise
    width: int = 640  # pixels (OAK-D stream of the paper)
    height: int = 400  # pixels


@dataclasses.dataclass
class AnalysisConf:
    min_displacement_px: float = 10.0  # moving-keypoint test (paper)
    max_seeds: int = 1000  # LK seeds over the whole first image
    tracker: str = "lk"  # temporal tracker of the "lk" method
    num_refs: int = 12  # rotated references of XFeat+RotRef (paper: M = 12)
    xfeat_top_k: int = 1024  # XFeat keypoints per image inside the motion mask
    mask_dilate_px: int = 8  # motion masks dilated by this for the matchers
    ratio_threshold: float = 10.0  # rank-1 verdict σ1/σ2 > this (paper)
    num_hypotheses: int = 256  # RANSAC-KU minimal samples per frame
    threshold_m: float = DEFAULT_THRESHOLD_M  # RANSAC-KU inlier distance, m (geometry.ransac)
    refine: str = "ray"  # "ray" (covariance-weighted GN) or "none" (plain KU, the paper's)
    seed: int = 0  # RANSAC keys


@dataclasses.dataclass
class RVRAnalysisConf:
    source: str = "sim"  # "sim" (record on the twin first) or "recordings"
    recordings: list[str] = field(default_factory=list)  # folders (source=recordings)
    methods: list[str] = field(default_factory=lambda: ["xfeat+rotref", "lk", "sift"])
    sim: SimConf = field(default_factory=SimConf)
    analysis: AnalysisConf = field(default_factory=AnalysisConf)
    acceptance_min: int = 4  # rank-1 on the active DoF in at least this many per kind
    keep_recordings: bool = False  # source=sim: keep recordings/ in the run dir (~15 MB a sequence)
    torch_threads: int = 1  # XFeat on CPU: more threads than cores stall on a shared machine
    figures: bool = True  # write the figures


ConfigStore.instance().store(name="rvr_analysis_schema", node=RVRAnalysisConf)


def _range(xs) -> list[float]:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return [min(xs), max(xs)] if xs else [float("nan"), float("nan")]


def tables_markdown(tables: dict, methods: list[str], threshold: float) -> str:
    from kpservo.viz.rvr_figures import label

    out = []
    titles = {"translation": "TABLE I: SE(3) translation analysis across {n} RVR+ translation "
              "sequences (σ1/σ2 of the 3×T translations)",
              "rotation": "TABLE II: SE(3) rotation analysis across {n} RVR+ rotation sequences "
              "(σ1/σ2 of the 3×T axis-angles)"}  # fmt: skip
    for kind in ("translation", "rotation"):
        if kind not in tables:
            continue
        n = max(t["count"] for t in tables[kind].values())
        out.append(titles[kind].format(n=n))
        out.append("")
        out.append("| Method | Tracking Quality (range) | RANSAC Inliers (range) | σ1/σ2 (range) "
                   f"| rank-1 (σ1/σ2 > {threshold:g}, active DoF = {kind}) |")  # fmt: skip
        out.append("| --- | --- | --- | --- | --- |")
        for m in methods:
            t = tables[kind].get(m)
            if t is None:
                continue
            q, i, r = t["tracking_quality"], t["mean_inliers"], t["sigma_ratio"]
            out.append(f"| {label(m)} | {q[0]:.1f}–{q[1]:.1f} | {i[0]:.1f}–{i[1]:.1f} | "
                       f"{r[0]:.2f}–{r[1]:.2f} | {t['rank1_count']}/{t['count']} |")  # fmt: skip
        out.append("")
    return "\n".join(out)


@hydra.main(version_base=None, config_path="../conf", config_name="rvr_analysis")
def main(cfg: DictConfig) -> dict:
    import numpy as np

    from kpservo.geometry.se2 import wrap_angle
    from kpservo.pipeline.estimate import PoseEstimatorConfig
    from kpservo.pipeline.rvr import (
        METHODS,
        AnalysisConfig,
        SimSequencesConfig,
        analyse_sequence,
        infer_kind,
        load_sequence,
        make_sim_sequences,
    )

    c: RVRAnalysisConf = OmegaConf.to_object(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    for m in c.methods:
        if m not in METHODS and m not in ("lk_anchored",):
            raise ValueError(f"methods: unknown {m!r}; use {list(METHODS)}")
    if any(m.startswith("xfeat") for m in c.methods):
        import torch

        torch.set_num_threads(max(1, c.torch_threads))
    a = c.analysis
    acfg = AnalysisConfig(
        estimator=PoseEstimatorConfig(num_hypotheses=a.num_hypotheses, threshold_m=a.threshold_m,
                                      refine=a.refine),
        min_displacement_px=a.min_displacement_px, max_seeds=a.max_seeds, tracker=a.tracker,
        num_refs=a.num_refs, xfeat_top_k=a.xfeat_top_k, mask_dilate_px=a.mask_dilate_px,
        ratio_threshold=a.ratio_threshold, seed=a.seed,
    )  # fmt: skip
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if c.source == "sim":
        sim = SimSequencesConfig(**dataclasses.asdict(c.sim))
        if c.keep_recordings:
            rec_dir = out / "recordings"
        else:
            tmp = tempfile.TemporaryDirectory(prefix="kpservo_rvr_")
            rec_dir = Path(tmp.name)
        paths = make_sim_sequences(rec_dir, sim)
        timings["record_s"] = time.perf_counter() - t0
    elif c.source == "recordings":
        if not c.recordings:
            raise ValueError("source=recordings needs recordings=[PATH, ...]")
        paths = [Path(p) for p in c.recordings]
    else:
        raise ValueError(f"source must be 'sim' or 'recordings', got {c.source!r}")

    results: dict[str, dict] = {m: {} for m in c.methods}
    sequences: dict[str, dict] = {}
    firsts: dict[str, dict] = {}  # the first sequence of each kind, for the figures
    first_images: dict[str, np.ndarray] = {}
    seconds = {m: 0.0 for m in c.methods}
    for path in paths:
        frames, commands, meta = load_sequence(path)
        kind = meta.get("kind") or infer_kind(commands)
        name = Path(path).name if Path(path).name != "recording" else Path(path).parent.name
        seq = {"kind": kind, "path": str(path), "frames": len(frames)}
        per_frame = meta.get("per_frame") or []
        truth = None
        if per_frame and all("pose_2d" in p for p in per_frame):
            poses = np.asarray([p["pose_2d"] for p in per_frame], float)
            truth = {"travel_m": float(np.hypot(*(poses[-1, :2] - poses[0, :2]))),
                     "rotation_deg": float(np.degrees(poses[-1, 2] - poses[0, 2]))}  # fmt: skip
            seq["truth"] = truth
        sequences[name] = seq
        for m in c.methods:
            log.info("%s: %s (%d frames)", name, m, len(frames))
            r = analyse_sequence(frames, m, acfg, kind=kind)
            s = r.summary()
            if truth is not None:
                s["true_travel_m"] = truth["travel_m"]
                s["true_rotation_deg"] = truth["rotation_deg"]
                s["travel_error_m"] = s["final_translation_m"] - truth["travel_m"]
                s["rotation_error_deg"] = s["total_rotation_deg"] - truth["rotation_deg"]
                # The cumulative angle is taken about the axis signed towards the camera;
                # a clockwise sequence is negative in both.
                s["final_heading_error_deg"] = float(np.degrees(wrap_angle(np.radians(
                    s["rotation_error_deg"]))))  # fmt: skip
            results[m][name] = s
            seconds[m] += r.seconds
            if kind not in firsts or m not in firsts[kind]:
                firsts.setdefault(kind, {})[m] = r
                first_images.setdefault(kind, frames[0].rgb)
    timings.update({f"{m}_s": v for m, v in seconds.items()})

    thr = a.ratio_threshold
    tables: dict[str, dict] = {}
    acceptance: dict[str, dict] = {m: {} for m in c.methods}
    for kind in ("translation", "rotation"):
        names = [n for n, s in sequences.items() if s["kind"] == kind]
        if not names:
            continue
        tables[kind] = {}
        for m in c.methods:
            rs = [results[m][n] for n in names]
            good = [r["active_dof"] == kind and r["sigma_ratio"] > thr for r in rs]
            tables[kind][m] = {
                "tracking_quality": _range(r["tracking_quality"] for r in rs),
                "mean_inliers": _range(r["mean_inliers"] for r in rs),
                "sigma_ratio": _range(r["sigma_ratio"] for r in rs),
                "rank1_count": int(sum(good)),
                "count": len(rs),
            }
            n_good = int(sum(good))
            need = min(c.acceptance_min, len(rs))
            acceptance[m][kind] = {"rank1_active": n_good, "of": len(rs), "pass": n_good >= need}
    md = tables_markdown(tables, c.methods, thr)
    (out / "tables.md").write_text(md)
    if c.figures and firsts:
        from kpservo.viz.rvr_figures import ratio_overview_figure, svd_figure, trajectories_figure

        trajectories_figure(out / "fig6_trajectories.png", firsts, first_images)
        svd_figure(out / "fig7_svd.png", firsts, thr)
        ratios = {k: {m: [results[m][n]["sigma_ratio"] for n, s in sequences.items()
                          if s["kind"] == k] for m in c.methods} for k in tables}  # fmt: skip
        ratio_overview_figure(out / "fig7_ratios_all.png", ratios, thr)
    timings["total_s"] = time.perf_counter() - t0
    import jax

    metrics = {
        "results": results,
        "sequences": sequences,
        "tables": tables,
        "acceptance": acceptance,
        "config": OmegaConf.to_container(cfg),
        "timings_s": timings,
        "machine": {
            "processor": platform.processor(),
            "platform": platform.platform(),
            "jax_devices": [str(d) for d in jax.devices()],
        },  # fmt: skip
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    log.info("\n%s", md)
    log.info("acceptance: %s", json.dumps(acceptance))
    log.info("outputs in %s (%.0f s)", out, timings["total_s"])
    return metrics


if __name__ == "__main__":
    main()
