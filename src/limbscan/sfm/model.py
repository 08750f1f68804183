"""The aligned sparse model's statistics, its files and its plot (stage D)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from limbscan.sfm.align import camera_centres


def model_stats(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    return {
        "registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "mean_observations_per_image": round(float(rec.compute_mean_observations_per_reg_image()),
                                             2),
    }


def rings(heights: np.ndarray, gap_mm: float = 25.0) -> np.ndarray:
    """Ring index of each camera: cameras grouped by height, a new ring at each gap."""
    order = np.argsort(heights)
    labels = np.zeros(len(heights), dtype=int)
    ring = 0
    for k in range(1, len(order)):
        if heights[order[k]] - heights[order[k - 1]] > gap_mm:
            ring += 1
        labels[order[k]] = ring
    return labels


def plot_model(rec: pycolmap.Reconstruction, path: Path, max_points: int = 20000) -> None:
    """Camera centres (coloured by ring) and sparse points, in the marker frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = camera_centres(rec)
    centres = np.array([by_name[n] for n in sorted(by_name)]).reshape(-1, 3)
    xyz = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(0).choice(len(xyz), max_points, replace=False)]
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    if len(xyz):
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], s=0.3, c="0.4", alpha=0.5, label="points")
    if len(centres):
        ax.plot(centres[:, 0], centres[:, 1], centres[:, 2], lw=0.4, c="0.6")
        labels = rings(centres[:, 2])
        cmap = plt.get_cmap("tab10")
        for ring in np.unique(labels):
            sel = labels == ring
            ax.scatter(centres[sel, 0], centres[sel, 1], centres[sel, 2], s=14,
                       color=cmap(int(ring) % 10), label=f"ring {ring + 1}")
        ax.legend(loc="upper left", fontsize=8, markerscale=2)
    allp = np.vstack([a for a in (xyz, centres) if len(a)]) if (len(xyz) or len(centres)) else None
    if allp is not None:
        mid = (allp.max(0) + allp.min(0)) / 2
        r = (allp.max(0) - allp.min(0)).max() / 2
        ax.set_xlim(mid[0] - r, mid[0] + r)
        ax.set_ylim(mid[1] - r, mid[1] + r)
        ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{rec.num_reg_images()} cameras, {rec.num_points3D()} points (marker frame)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(suffix=".png", dir=path.parent, delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        fig.savefig(tmp_path, dpi=110)
        tmp_path.chmod(0o644)
        os.replace(tmp_path, path)
    finally:
        plt.close(fig)
        tmp_path.unlink(missing_ok=True)
