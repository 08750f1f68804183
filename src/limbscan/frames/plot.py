"""The sharpness plot of stage frames (see :mod:`limbscan.frames`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from limbscan.fileio import atomic_path


def plot_sharpness(path: Path, times: np.ndarray, scores: np.ndarray, thr: np.ndarray | None,
                   selected: Sequence[int], title: str, xlabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 3.6), dpi=100)
    ax.plot(times, scores, lw=0.8, color="0.4", label="sharpness (Laplacian variance)")
    if thr is not None:
        ax.plot(times, thr, lw=0.8, color="tab:orange", label="local threshold")
    sel = np.asarray(list(selected), dtype=int)
    if len(sel):
        ax.scatter(times[sel], scores[sel], s=12, color="tab:green", zorder=3,
                   label=f"selected ({len(sel)})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("sharpness")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
