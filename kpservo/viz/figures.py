"""Matplotlib figures in the style of the paper (Agg backend, written to files)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Lay out, write and close a matplotlib figure; -> its path."""
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def servo_error_plot(
    path: str | Path,
    runs: dict[str, tuple[np.ndarray, np.ndarray]],
    labels: list[str],
    title: str = "Feedback error in configuration space",
) -> Path:
    """Fig. 5 style: e_i = q*_i − q_i per configuration variable over control steps.

    runs: name -> (q (K, d), q_goal (d,)); labels: d axis names (e.g. 'q1 [m]').
    """
    d = len(labels)
    fig, axes = plt.subplots(d, 1, figsize=(7, 2.1 * d), sharex=True, squeeze=False)
    for name, (q, q_goal) in runs.items():
        q = np.asarray(q)
        if q.size == 0:
            continue
        e = np.asarray(q_goal)[None, :] - q
        for i in range(d):
            axes[i, 0].plot(np.arange(1, len(e) + 1), e[:, i], label=name)
    for i, lab in enumerate(labels):
        axes[i, 0].axhline(0.0, color="0.6", lw=0.8)
        axes[i, 0].set_ylabel(f"e of {lab}")
        axes[i, 0].grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right")
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("control step k")
    return save_figure(fig, path)


def singular_value_plot(
    path: str | Path, sv_t: np.ndarray, sv_r: np.ndarray, ratio_threshold: float = 10.0
) -> Path:
    """Fig. 7 style: singular values of the translation and axis-angle matrices, and σ_i/σ_{i+1}."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for ax, sv, name, unit in (
        (axes[0], sv_t, "translation", "m"),
        (axes[1], sv_r, "rotation", "rad"),
    ):
        sv = np.asarray(sv, float)
        ax.bar(np.arange(1, len(sv) + 1), sv, color="tab:blue")
        ax.set_yscale("log")
        ax.set_xticks(np.arange(1, len(sv) + 1), [f"σ{i}" for i in range(1, len(sv) + 1)])
        ratios = sv[:-1] / np.maximum(sv[1:], 1e-30)
        txt = ", ".join(f"σ{i + 1}/σ{i + 2} = {r:.3g}" for i, r in enumerate(ratios))
        ax.set_title(f"{name} ({unit})\n{txt}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        f"PCA of the identification poses (rank threshold {ratio_threshold:g})", fontsize=10
    )
    return save_figure(fig, path)
