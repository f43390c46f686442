"""What the relative-pose app writes and prints: per_frame.csv, errors.png, metrics.json and the
side-by-side table of the estimators' median errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

# Row label in the printed table, the metrics.json block it reads (None: the top level, ours)
# and the plot's line style.
ESTIMATORS = (
    ("ours", None, "o-"),
    ("baseline (SIFT, nearest depth)", "baseline", "s--"),
    ("Open3D hybrid RGB-D odometry", "open3d", "^:"),
)


def write_per_frame_csv(path: Path, ids, ours: list[dict], errors: dict[str, np.ndarray]) -> None:
    """One row a frame: ours' errors and fit counts, then each other estimator's errors.

    errors: name -> (T, 2) rotation deg, translation m; "ours" first, then e.g. "baseline",
    "open3d" (their columns are prefixed with the name)."""
    err = errors["ours"]
    others = [(name, e) for name, e in errors.items() if name != "ours"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = [
            "k",
            "frame_id",
            "rotation_error_deg",
            "translation_error_m",
            "num_matches",
            "num_inliers",
            "ok",
            "chained",
        ]
        for name, _ in others:
            head += [f"{name}_rotation_error_deg", f"{name}_translation_error_m"]
        w.writerow(head)
        for k, r in enumerate(ours):
            row = [
                k,
                ids[k],
                f"{err[k, 0]:.6f}",
                f"{err[k, 1]:.6f}",
                r["num_matches"],
                r["num_inliers"],
                int(r["ok"]),
                int(r["chained"]),
            ]
            for _, e in others:
                row += [f"{e[k, 0]:.6f}", f"{e[k, 1]:.6f}"]
            w.writerow(row)


def write_metrics(path: Path, metrics: dict) -> None:
    with open(path, "w") as fh:
        json.dump(metrics, fh, indent=2)


def plot_errors(path: Path, ids, errors: dict[str, np.ndarray]) -> None:
    """errors.png: rotation and translation error per frame, one line per estimator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {key or "ours": (label, style) for label, key, style in ESTIMATORS}
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), constrained_layout=True)
    for a, col, lab in ((ax[0], 0, "rotation error [deg]"), (ax[1], 1, "translation error [m]")):
        for name, err in errors.items():
            label, style = styles.get(name, (name, "x-"))
            a.plot(ids, err[:, col], style, ms=3, label=label)
        a.set_xlabel("frame")
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle("pose relative to the first frame vs. the folder's poses")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_table(metrics: dict) -> str:
    """The estimators that ran, side by side: median (p90) rotation error in degrees and
    translation error in centimetres, and the ratio of ours to each of them."""
    lines = [
        f"{'estimator':32s} {'rotation deg':>18s} {'translation cm':>18s}  ours / it (rot, trans)",
    ]
    for label, key, _ in ESTIMATORS:
        block = metrics if key is None else metrics.get(key)
        if not isinstance(block, dict) or "rotation_error_deg" not in block:
            continue
        rot, trans = block["rotation_error_deg"], block["translation_error_m"]
        ratio = metrics.get(f"ratio_to_{key}") if key else None
        tail = ""
        if ratio:
            tail = f"  {ratio['rotation_median']:.2f}, {ratio['translation_median']:.2f}"
        lines.append(
            f"{label:32s} {rot['median']:8.3f} ({rot['p90']:7.3f}) "
            f"{100 * trans['median']:8.2f} ({100 * trans['p90']:7.2f}){tail}"
        )
    o3d = metrics.get("open3d")
    if isinstance(o3d, dict) and "rotation_error_deg" not in o3d:
        lines.append(f"{'Open3D hybrid RGB-D odometry':32s} not run: {o3d['reason']}")
    return "\n".join(lines)
