"""Headless pictures (matplotlib Agg): a mesh coloured by a per-vertex value seen from
several sides, drawn as depth-sorted, back-face-culled, shaded triangles."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import open3d as o3d
import trimesh
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from scipy.spatial import cKDTree

VIEWS: tuple[tuple[str, float], ...] = (
    ("front (+y)", 90.0),
    ("right (+x)", 0.0),
    ("back (-y)", 270.0),
    ("left (-x)", 180.0),
)
"""(label, azimuth in degrees around the limb axis) of the default views."""


def decimate(
    mesh: trimesh.Trimesh, values: np.ndarray, max_faces: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and per-vertex values of a mesh reduced to about ``max_faces``
    (vertex clustering; values carried over from the nearest original vertex)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f, np.asarray(values, dtype=np.float64)
    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32))
    )
    # Vertex clustering is linear-time (quadric decimation takes ~20 s on 400k faces).
    voxel = 1.6 * math.sqrt(float(mesh.area) / max_faces)
    small = om.simplify_vertex_clustering(voxel, o3d.geometry.SimplificationContraction.Average)
    sv = np.asarray(small.vertices)
    sf = np.asarray(small.triangles, dtype=np.int64)
    _, idx = cKDTree(v).query(sv)
    return sv, sf, np.asarray(values, dtype=np.float64)[idx]


def render_views(
    mesh: trimesh.Trimesh,
    values: np.ndarray,
    frame: np.ndarray,
    title: str,
    label: str,
    cmap: str = "coolwarm",
    vmin: float | None = None,
    vmax: float | None = None,
    views: Sequence[tuple[str, float]] = VIEWS,
    max_faces: int = 40_000,
    dpi: int = 110,
) -> bytes:
    """PNG of ``mesh`` coloured by per-vertex ``values`` (NaN = grey) from ``views``
    around the z axis of the axial ``frame`` (4x4, mesh -> axial), limb axis up."""
    v, f, val = decimate(mesh, values, max_faces)
    v = trimesh.transform_points(v, frame)
    finite = np.isfinite(val)
    if vmin is None or vmax is None:
        lim = float(np.nanpercentile(np.abs(val[finite]), 99)) if finite.any() else 1.0
        vmin, vmax = (-lim, lim) if vmin is None and vmax is None else (vmin or 0.0, vmax or lim)
    norm = Normalize(vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-9)
    colormap = plt.get_cmap(cmap)
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    fv = val[f]
    count = np.isfinite(fv).sum(axis=1)
    fval = np.where(count > 0, np.nansum(np.nan_to_num(fv, nan=0.0), axis=1) / np.maximum(count, 1), np.nan)
    base = np.where(
        np.isfinite(fval)[:, None], colormap(norm(np.nan_to_num(fval))), np.array([0.55, 0.55, 0.55, 1.0])
    )
    fig, axes = plt.subplots(1, len(views), figsize=(3.2 * len(views) + 0.8, 4.6), dpi=dpi)
    axes = np.atleast_1d(axes)
    for ax, (name, az) in zip(axes, views, strict=True):
        a = np.radians(az)
        cam = np.array([np.cos(a), np.sin(a), 0.0])
        right = np.array([-np.sin(a), np.cos(a), 0.0])
        facing = normals @ cam
        vis = facing > 0
        depth = (tri[vis].mean(axis=1)) @ cam
        order = np.argsort(depth)
        t2 = np.stack([tri[vis] @ right, tri[vis][:, :, 2]], axis=-1)[order]
        shade = (0.35 + 0.65 * facing[vis])[order, None]
        colors = base[vis][order].copy()
        colors[:, :3] *= shade
        ax.add_collection(PolyCollection(list(t2), facecolors=colors, edgecolors="none", antialiased=False))
        ax.set_xlim(float((v @ right).min()), float((v @ right).max()))
        ax.set_ylim(float(v[:, 2].min()), float(v[:, 2].max()))
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name, fontsize=9)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=colormap)
    fig.colorbar(sm, ax=list(axes), fraction=0.025, pad=0.02, label=label)
    fig.suptitle(title, fontsize=10)
    return _png(fig)


def _png(fig: plt.Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def perimeter_plot(
    heights: Sequence[float],
    ref_mm: Sequence[float],
    test_mm: Sequence[float],
    errors_pct: Sequence[float],
    limit_pct: float,
    title: str,
) -> bytes:
    """PNG: perimeters of reference and test against height, and the relative error
    per slice with the ±limit band."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.8), dpi=110)
    a1.plot(ref_mm, heights, "o-", label="reference")
    a1.plot(test_mm, heights, "s--", label="test")
    a1.set_xlabel("perimeter (mm)")
    a1.set_ylabel("height (mm)")
    a1.legend()
    a1.grid(alpha=0.3)
    colors = ["tab:green" if abs(e) <= limit_pct else "tab:red" for e in errors_pct]
    step = (max(heights) - min(heights)) / max(len(heights) - 1, 1) if len(heights) > 1 else 1.0
    a2.barh(heights, errors_pct, height=0.7 * step, color=colors)
    for x in (-limit_pct, limit_pct):
        a2.axvline(x, color="red", ls="--", lw=1)
    a2.axvline(0, color="black", lw=0.8)
    a2.set_xlabel("perimeter error (%)")
    a2.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def box_plots(
    groups: dict[str, dict[str, list[float]]], panels: Sequence[tuple[str, str, Sequence[float]]], title: str
) -> bytes:
    """Box plots like the paper's Figures 6 and 7: one panel per metric, one box per
    (modality, limb model); green triangles = means; red dashed lines = thresholds.

    ``groups`` maps a group label ("modality / model") to {metric key: values};
    ``panels`` is (metric key, axis label, threshold lines)."""
    labels = list(groups)
    n = len(panels)
    fig, axes = plt.subplots(
        1, n, figsize=(max(3.0, 0.55 * len(labels) + 1.5) * n, 4.6), dpi=100, squeeze=False
    )
    for ax, (key, ylabel, lines) in zip(axes[0], panels, strict=True):
        data = [[x for x in groups[g].get(key, []) if x is not None and np.isfinite(x)] for g in labels]
        pos = [i + 1 for i, d in enumerate(data) if d]
        ax.boxplot(
            [d for d in data if d],
            positions=pos,
            showmeans=True,
            whis=1.5,
            meanprops={"marker": "^", "markerfacecolor": "green", "markeredgecolor": "green"},
        )
        for y in lines:
            ax.axhline(y, color="red", ls="--", lw=1)
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title)
    fig.tight_layout()
    return _png(fig)
