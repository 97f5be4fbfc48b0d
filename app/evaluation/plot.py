"""The evaluation plot: estimated vs true height per object, and error vs distance."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.evaluation.report import ObjectScores


def save_report_plot(scores: ObjectScores, path: str | Path, title: str = "") -> None:
    """Write a two-panel PNG over the clean measured objects, one colour per KITTI type.

    Left: estimated vs true height (m) with the y = x line. Right: signed error (m) vs the
    true ground distance (m). Uses matplotlib's Agg backend (no display needed).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = scores.clean & scores.matched & np.isfinite(scores.est_height_m)
    types = np.array(scores.type, dtype=object)
    fig, (ax_h, ax_d) = plt.subplots(1, 2, figsize=(11, 4.5))
    for name in sorted(set(types[shown].tolist())):
        mask = shown & (types == name)
        ax_h.scatter(scores.gt_height_m[mask], scores.est_height_m[mask], s=14, label=name)
        ax_d.scatter(scores.gt_distance_m[mask], scores.error_m[mask], s=14, label=name)
    if shown.any():
        lo = float(min(scores.gt_height_m[shown].min(), scores.est_height_m[shown].min()))
        hi = float(max(scores.gt_height_m[shown].max(), scores.est_height_m[shown].max()))
        ax_h.plot([lo, hi], [lo, hi], color="grey", linewidth=1, label="y = x")
    ax_h.set_xlabel("true height (m)")
    ax_h.set_ylabel("estimated height (m)")
    ax_h.set_title("estimated vs true height")
    ax_d.axhline(0.0, color="grey", linewidth=1)
    ax_d.set_xlabel("true distance (m)")
    ax_d.set_ylabel("height error (m)")
    ax_d.set_title("error vs distance")
    for ax in (ax_h, ax_d):
        ax.grid(alpha=0.3)
        if shown.any():
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(Path(path), dpi=110)
    plt.close(fig)
