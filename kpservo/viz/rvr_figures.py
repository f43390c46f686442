"""Figures of the RVR+ analysis in the style of the paper's Figs. 6 and 7 (Agg, to files).

Inputs are ``kpservo.pipeline.rvr.MethodAnalysis`` objects (duck-typed here: only their arrays
and a few attributes are read), keyed ``{kind: {method: analysis}}``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kpservo.viz.figures import save_figure  # noqa: E402

LABELS = {"xfeat+rotref": "XFeat+RotRef", "lk": "LK", "sift": "SIFT",
          "lk_anchored": "LK (anchored)", "cotracker3": "CoTracker3"}  # fmt: skip


def label(method: str) -> str:
    return LABELS.get(method, method)


def _crop_box(uv: np.ndarray, shape: tuple[int, int], margin: int = 40) -> tuple[int, ...]:
    h, w = shape
    if uv.size == 0:
        return 0, w, 0, h
    u0, v0 = np.floor(uv.reshape(-1, 2).min(axis=0)).astype(int) - margin
    u1, v1 = np.ceil(uv.reshape(-1, 2).max(axis=0)).astype(int) + margin
    return max(u0, 0), min(u1, w), max(v0, 0), min(v1, h)


def trajectories_figure(
    path: str | Path,
    results: dict[str, dict[str, object]],
    images: dict[str, np.ndarray],
    n_best: int = 6,
) -> Path:
    """Fig. 6 style: the ``n_best`` keypoints of each method (lowest mean residual among those
    tracked throughout) drawn over I_0, one row per kind, one column per method.

    results: {kind: {method: MethodAnalysis}}; images: {kind: I_0 (H, W, 3) uint8}.
    """
    kinds = list(results)
    methods = list(dict.fromkeys(m for k in kinds for m in results[k]))
    fig, axes = plt.subplots(len(kinds), len(methods), figsize=(3.6 * len(methods),
                             3.0 * len(kinds)), squeeze=False)  # fmt: skip
    colours = plt.cm.tab10(np.arange(n_best) % 10)
    for i, kind in enumerate(kinds):
        for j, method in enumerate(methods):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            res = results[kind].get(method)
            if res is None:
                ax.set_visible(False)
                continue
            best = res.best_keypoints(n_best)
            uv, vis = res.uv[:, best], res.visible[:, best]
            img = images[kind]
            u0, u1, v0, v1 = _crop_box(res.uv[res.visible], img.shape[:2])
            ax.imshow(img[v0:v1, u0:u1], extent=(u0 - 0.5, u1 - 0.5, v1 - 0.5, v0 - 0.5))
            for n in range(len(best)):
                tr = np.where(vis[:, n : n + 1], uv[:, n], np.nan)
                ax.plot(tr[:, 0], tr[:, 1], "-", color=colours[n], lw=1.2)
                ax.plot(tr[:, 0], tr[:, 1], ".", color=colours[n], ms=3)
                ax.plot(uv[0, n, 0], uv[0, n, 1], "o", mfc="none", mec="w", ms=6)
            ax.set_xlim(u0, u1)
            ax.set_ylim(v1, v0)
            ax.set_title(f"{label(method)}: {kind}", fontsize=9)
    fig.suptitle(f"{n_best} best keypoint trajectories per method (over I_0)", fontsize=10)
    return save_figure(fig, path, dpi=110)


def _ratio_axes(ax, ratio_threshold: float, ylabel: str, title: str) -> None:
    """σ1/σ2 axes: log scale, the rank-1 threshold as a dashed red line, legend, grid."""
    ax.axhline(ratio_threshold, color="tab:red", ls="--", lw=1, label="rank-1 threshold")
    ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")


def svd_figure(
    path: str | Path, results: dict[str, dict[str, object]], ratio_threshold: float = 10.0
) -> Path:
    """Fig. 7 style: left, translation magnitude (translation sequence) and cumulative signed
    rotation angle (rotation sequence) over time per method; right, σ1/σ2 of the 3×T matrix of
    translations / axis-angles per method, with the rank-1 threshold."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.4), squeeze=False)
    rows = [("translation", "translation magnitude [cm]", "translations"),
            ("rotation", "cumulative rotation [deg]", "axis-angles")]  # fmt: skip
    for i, (kind, ylab, what) in enumerate(rows):
        ax, bx = axes[i, 0], axes[i, 1]
        res = results.get(kind, {})
        names, ratios = [], []
        for method, r in res.items():
            k = np.arange(len(r.ok))
            if kind == "translation":
                y = 100.0 * np.linalg.norm(r.translation, axis=1)
                ratio = r.ratio_t
            else:
                y = r.cumulative_angle_deg
                ratio = r.ratio_r
            ax.plot(k, np.where(r.ok, y, np.nan), ".-", label=label(method))
            names.append(label(method))
            ratios.append(ratio)
        ax.set_xlabel("frame k")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
        if res:
            ax.legend(fontsize=8)
        ax.set_title(f"{kind} sequence", fontsize=9)
        bars = bx.bar(np.arange(len(names)), ratios, color="tab:blue")
        bx.bar_label(bars, [f"{x:.1f}" for x in ratios], fontsize=8)
        bx.set_xticks(np.arange(len(names)), names)
        _ratio_axes(bx, ratio_threshold, "σ1/σ2", f"SVD of the 3×T matrix of {what}")
    return save_figure(fig, path, dpi=110)


def ratio_overview_figure(
    path: str | Path, ratios: dict[str, dict[str, list[float]]], ratio_threshold: float = 10.0
) -> Path:
    """σ1/σ2 on the active DoF of every sequence: ratios {kind: {method: [per sequence]}}."""
    kinds = list(ratios)
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 3.4), squeeze=False)
    for ax, kind in zip(axes[0], kinds, strict=True):
        methods = list(ratios[kind])
        width = 0.8 / max(len(methods), 1)
        for j, m in enumerate(methods):
            r = np.asarray(ratios[kind][m], float)
            ax.bar(np.arange(len(r)) + j * width, r, width, label=label(m))
        ax.set_xlabel("sequence")
        _ratio_axes(ax, ratio_threshold, "σ1/σ2 (active DoF)", f"{kind} sequences")
    return save_figure(fig, path, dpi=110)


def planar_figure(path: str | Path, states: np.ndarray, goal: np.ndarray, segments: np.ndarray,
                  truth: np.ndarray | None = None) -> Path:  # fmt: skip
    """Turn–drive–turn: estimated (x, y) path coloured by segment, heading arrows, the goal.

    states: (K, 3) (x m, y m, heading rad); goal: (3,); segments: (K,) int; truth: optional
    (K, 3) true states in the same frame.
    """
    states = np.asarray(states, float)
    fig, ax = plt.subplots(figsize=(5, 4.4))
    for s in np.unique(segments):
        m = segments == s
        ax.plot(states[m, 0], states[m, 1], ".-", ms=3, label=f"segment {int(s) + 1}")
    if truth is not None and len(truth):
        ax.plot(truth[:, 0], truth[:, 1], "k:", lw=1, label="truth")
    for x, y, th in states[:: max(1, len(states) // 12)]:
        ax.arrow(x, y, 0.03 * np.cos(th), 0.03 * np.sin(th), head_width=0.008, color="0.4")
    ax.plot(goal[0], goal[1], "r*", ms=12, label="goal")
    ax.arrow(goal[0], goal[1], 0.05 * np.cos(goal[2]), 0.05 * np.sin(goal[2]), head_width=0.01,
             color="r")  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x along the discovered translation axis [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path, dpi=110)
