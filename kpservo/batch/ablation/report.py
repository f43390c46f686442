"""Aggregation of ablation jobs: every summary.json below a directory into summary.csv,
summary.md and PNG plots (Wilson 95 % bars), and the Hydra callback that runs it."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from kpservo.batch.ablation.config import NOISE_AXES, STATIC_AXES, TRACED_AXES
from kpservo.batch.ablation.job import wilson_interval
from kpservo.batch.distributed import is_lead_process

SUMMARY_COLUMNS = (
    "profile", "eff_pixel_sigma_px", "pixel_noise_scale", "pixel_sigma_px", "eff_depth_sigma_rel",
    "eff_outlier_rate", "eff_dropout_rate", "gains", "kp", "kd", "ransac_threshold_m", "tilt_deg",
    "num_keypoints", "num_hypotheses", "worlds", "successes", "success_rate", "success_ci95_low",
    "success_ci95_high", "dims_correct_rate", "median_final_error_translation_m",
    "median_final_error_rotation_deg", "median_steps", "median_ransac_inliers", "job",
)  # fmt: skip


def aggregate(sweep_dir: str | Path, *, plots: bool = True) -> list[dict]:
    """Collect every ``summary.json`` below ``sweep_dir`` into one table (a row per cell);
    write ``summary.csv``, ``summary.md`` and the plots (PNG) into ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    files = sorted(p for p in sweep_dir.rglob("summary.json") if p.parent != sweep_dir)
    if not files and (sweep_dir / "summary.json").is_file():
        files = [sweep_dir / "summary.json"]
    if not files:
        raise ValueError(f"no summary.json below {sweep_dir}: nothing to aggregate")
    rows = []
    for f in files:
        try:
            data = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from exc
        for r in data:
            r = dict(r)
            r.pop("engine", None)
            r["job"] = str(f.parent.relative_to(sweep_dir)) or "."
            rows.append(r)
    rows.sort(key=lambda r: tuple(_sort_key(r.get(k)) for k in SUMMARY_COLUMNS[:13]))
    cols = [c for c in SUMMARY_COLUMNS if any(c in r for r in rows)]
    with open(sweep_dir / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (sweep_dir / "summary.md").write_text(markdown_table(rows))
    if plots:
        make_plots(rows, sweep_dir)
    return rows


def _sort_key(v):
    if v is None:
        return (0, "")
    if isinstance(v, (int, float)):
        return (1, float(v))
    return (2, str(v))


def varying_axes(rows: list[dict]) -> list[str]:
    """Axes whose value differs between rows."""
    out = []
    for k in TRACED_AXES + STATIC_AXES:
        if len({json.dumps(r.get(k)) for r in rows}) > 1:
            out.append(k)
    return out


def markdown_table(rows: list[dict]) -> str:
    vary = varying_axes(rows)
    show = [k for k in vary if k not in ("pixel_noise_scale",)]
    if "pixel_noise_scale" in vary or "pixel_sigma_px" in vary:
        show.append("eff_pixel_sigma_px")
    head = show + ["worlds", "success (95 % CI)", "dims correct", "median final t (mm)",
                   "median final r (deg)", "median steps"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        vals = [_fmt(r.get(k)) for k in show]
        vals += [
            str(r["worlds"]),
            f"{r['success_rate']:.2f} [{r['success_ci95_low']:.2f}, {r['success_ci95_high']:.2f}]",
            f"{r['dims_correct_rate']:.2f}",
            f"{1e3 * r['median_final_error_translation_m']:.2f}",
            f"{r['median_final_error_rotation_deg']:.2f}",
            _fmt(r["median_steps"]),
        ]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def _pool(rows: list[dict]) -> tuple[float, float, float, int]:
    k = sum(r["successes"] for r in rows)
    n = sum(r["worlds"] for r in rows)
    lo, hi = wilson_interval(k, n)
    return k / max(n, 1), lo, hi, n


def _group(rows, keys):
    out: dict = {}
    for r in rows:
        out.setdefault(tuple(json.dumps(r.get(k)) for k in keys), []).append(r)
    return out


def make_plots(rows: list[dict], out_dir: Path) -> list[Path]:
    """success vs noise (panel per gain set, line per profile), success vs gains, success per
    tracker, and success vs every other varying axis; Wilson 95 % bars; rates pooled over the
    axes a plot does not show."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vary = varying_axes(rows)
    written = []
    profiles = sorted({r["profile"] for r in rows})
    noise = next((a for a in NOISE_AXES if a in vary), None)

    def line_plot(ax, sub, xkey, categorical=False):
        for prof in profiles:
            pr = [r for r in sub if r["profile"] == prof]
            if not pr:
                continue
            groups = _group(pr, [xkey])
            xs, ys, lo, hi = [], [], [], []
            for g, rs in groups.items():
                p, l_, h_, _ = _pool(rs)
                xs.append(json.loads(g[0]))
                ys.append(p)
                lo.append(max(p - l_, 0.0))  # rounding can put a bound a hair past p
                hi.append(max(h_ - p, 0.0))
            order = sorted(range(len(xs)), key=lambda i: _sort_key(xs[i]))
            xs = [xs[i] for i in order]
            xv = list(range(len(xs))) if categorical else xs
            ax.errorbar(xv, [ys[i] for i in order], yerr=[[lo[i] for i in order],
                        [hi[i] for i in order]], marker="o", capsize=3, label=prof)  # fmt: skip
            if categorical:
                ax.set_xticks(range(len(xs)), [str(x) for x in xs])
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.set_ylabel("success rate")

    if noise is not None:
        xkey = "eff_pixel_sigma_px" if noise in ("pixel_sigma_px", "pixel_noise_scale") else noise
        panels = sorted({r["gains"] for r in rows}) if "gains" in vary else [None]
        fig, axs = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
        for ax, g in zip(axs[0], panels, strict=True):
            sub = [r for r in rows if g is None or r["gains"] == g]
            line_plot(ax, sub, xkey)
            if xkey == "eff_pixel_sigma_px":
                ax.set_xscale("log", base=2)
            ax.set_xlabel({"eff_pixel_sigma_px": "pixel noise σ (px)"}.get(xkey, xkey))
            if g is not None:
                kp, kd = sub[0]["kp"], sub[0]["kd"]
                ax.set_title(f"gains {g} (kp {kp:g}, kd {kd:g})")
        axs[0][0].legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_vs_noise.png"))
    if "gains" in vary:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
        line_plot(ax, rows, "gains", categorical=True)
        ax.set_xlabel("gain set" + (f" (pooled over {noise})" if noise else ""))
        ax.legend(fontsize=8)
        gains = sorted({r["gains"] for r in rows})
        for i, prof in enumerate(profiles):
            ys = []
            for g in gains:
                med = [r["median_steps"] for r in rows if r["profile"] == prof
                       and r["gains"] == g and not math.isnan(r["median_steps"])]  # fmt: skip
                ys.append(float(np.mean(med)) if med else float("nan"))
            ax2.plot(range(len(gains)), ys, marker="o", color=f"C{i}", label=prof)
        ax2.set_xticks(range(len(gains)), gains)
        ax2.set_xlabel("gain set")
        ax2.set_ylabel("steps to converge (mean of cell medians)")
        ax2.grid(alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_vs_gains.png"))
    if len(profiles) > 1:
        fig, ax = plt.subplots(figsize=(1.2 * len(profiles) + 2, 3.6))
        for i, prof in enumerate(profiles):
            p, lo, hi, n = _pool([r for r in rows if r["profile"] == prof])
            ax.bar(i, p, yerr=[[max(p - lo, 0.0)], [max(hi - p, 0.0)]], capsize=4, color=f"C{i}")
        ax.set_xticks(range(len(profiles)), profiles)
        ax.set_ylim(0, 1.03)
        ax.set_ylabel("success rate (pooled)")
        ax.grid(alpha=0.3, axis="y")
        fig.tight_layout()
        written.append(_save(fig, out_dir / "success_per_tracker.png"))
    for a in vary:
        if a in ("profile", "gains", noise, "pixel_noise_scale"):
            continue
        fig, ax = plt.subplots(figsize=(4.5, 3.6))
        line_plot(ax, rows, a, categorical=a == "tilt_deg" and None in {r[a] for r in rows})
        ax.set_xlabel(a)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"success_vs_{a}.png"))
    return written


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Hydra callback: aggregate when a run or a sweep ends
# ---------------------------------------------------------------------------------------------

try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover - hydra is a dependency of the apps only
    _HydraCallback = object


class AggregateCallback(_HydraCallback):
    """``hydra.callbacks``: after a single run, aggregate its directory; after a multirun, the
    sweep directory (runs in the launching process, whatever the launcher)."""

    def on_run_end(self, config, **kwargs) -> None:
        if config.get("aggregate", True) and is_lead_process():  # process 0 only
            _aggregate_quietly(Path(config.hydra.runtime.output_dir))

    def on_multirun_end(self, config, **kwargs) -> None:
        if config.get("aggregate", True):
            _aggregate_quietly(Path(config.hydra.sweep.dir))


def _aggregate_quietly(path: Path) -> None:
    import logging

    log = logging.getLogger("kpservo.ablate")
    try:
        rows = aggregate(path)
        log.info("aggregated %d cells into %s (summary.csv, summary.md, plots)", len(rows), path)
    except ValueError as exc:
        log.warning("aggregation skipped: %s", exc)
