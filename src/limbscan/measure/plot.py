"""Stage measure's figure: the limb with its slice rings and the cut, beside the
perimeters and widths against height."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

from limbscan.measure.figures import Measurements
from limbscan.measure.sections import section_loops


def _view(points: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Orthographic view: (u right, v up, depth toward the viewer)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    right = np.array([-math.sin(a), math.cos(a), 0.0])
    toward = np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)])
    up = np.cross(toward, right)
    return np.stack([points @ right, points @ up, points @ toward], axis=-1)


def plot_measurements(mesh_ax: trimesh.Trimesh, m: Measurements, path: Path,
                      title: str = "", max_faces: int = 40000) -> None:
    """A PNG: the limb (axial frame) with the slice rings and the cut drawn, beside
    perimeter and widths against height. Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from limbscan.fileio import atomic_path

    shown = mesh_ax
    if len(shown.faces) > max_faces:
        try:
            import pymeshlab

            ms = pymeshlab.MeshSet()
            ms.add_mesh(pymeshlab.Mesh(np.asarray(shown.vertices, np.float64),
                                       np.asarray(shown.faces, np.int32)))
            # vertex clustering: fast, and plenty for a picture
            cell = math.sqrt(2.0 * float(shown.area) / max_faces)
            ms.meshing_decimation_clustering(threshold=pymeshlab.PureValue(cell))
            cm = ms.current_mesh()
            shown = trimesh.Trimesh(cm.vertex_matrix(), cm.face_matrix(), process=False)
        except Exception:  # display only: fall back to every n-th face
            keep = np.arange(0, len(shown.faces), len(shown.faces) // max_faces + 1)
            shown = trimesh.Trimesh(shown.vertices, shown.faces[keep], process=False)
    az, el = -60.0, 15.0
    uvd = _view(np.asarray(shown.vertices), az, el)
    tri = uvd[shown.faces]
    order = np.argsort(tri[:, :, 2].mean(1))
    normals_v = _view(np.asarray(shown.face_normals), az, el)
    light = np.array([0.3, 0.5, 0.81])
    shade = np.clip(np.abs(normals_v @ light), 0.15, 1.0)
    colours = np.stack([0.85 * shade, 0.72 * shade, 0.62 * shade, np.ones_like(shade)], 1)

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 6.5),
                                   gridspec_kw={"width_ratios": [1.0, 1.1]})
    ax0.add_collection(PolyCollection(list(tri[order][:, :, :2]), facecolors=colours[order],
                                      edgecolors="none"))
    toward = _view(np.eye(3), az, el)[:, 2]
    for i, s in enumerate(m.slices):
        for loop in section_loops(mesh_ax, s.height_mm):
            p = _view(loop, az, el)
            c = loop.mean(0)
            front = (loop - c) @ toward >= 0
            closed = np.vstack([p, p[:1]])
            fr = np.append(front, front[0])
            ax0.plot(np.where(fr, closed[:, 0], np.nan), np.where(fr, closed[:, 1], np.nan),
                     color="tab:blue", lw=1.4)
            ax0.plot(np.where(~fr, closed[:, 0], np.nan), np.where(~fr, closed[:, 1], np.nan),
                     color="tab:blue", lw=0.6, ls=":")
        if i in (0, len(m.slices) - 1):
            ax0.annotate(f"{s.perimeter_mm:.0f} mm",
                         (float(_view(np.array([[0.0, 0.0, s.height_mm]]), az, el)[0, 0]),
                          float(_view(np.array([[0.0, 0.0, s.height_mm]]), az, el)[0, 1])),
                         fontsize=7, color="tab:blue")
    for loop in section_loops(mesh_ax, m.cut_height_mm + 1e-6):
        p = _view(loop, az, el)
        ax0.plot(*np.vstack([p, p[:1]])[:, :2].T, color="tab:red", lw=1.6)
    ax0.set_aspect("equal")
    ax0.autoscale_view()
    ax0.set_axis_off()
    ax0.set_title(f"ROI {m.roi_length_mm:.0f} mm, {m.volume_ml:.1f} mL "
                  f"(red: cut at {m.cut_height_mm:.0f} mm)", fontsize=10)

    h = [s.height_mm for s in m.slices]
    ax1.plot([s.perimeter_mm for s in m.slices], h, "o-", color="tab:blue", label="perimeter")
    ax1.set_xlabel("perimeter (mm)")
    ax1.set_ylabel(f"height (mm, axis: {m.axis})")
    ax1.axhline(m.cut_height_mm, color="tab:red", lw=1, ls="--", label="ROI cut")
    ax1.axhline(m.distal_height_mm, color="grey", lw=1, ls=":", label="distal end")
    ax1.grid(alpha=0.3)
    ax2 = ax1.twiny()
    ax2.plot([s.width_ml_mm for s in m.slices], h, "s--", color="tab:green", ms=4,
             label="width ML")
    ax2.plot([s.width_ap_mm for s in m.slices], h, "^--", color="tab:orange", ms=4,
             label="width AP")
    ax2.set_xlabel("width (mm)")
    lines = ax1.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax1.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
