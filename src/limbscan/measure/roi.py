"""The distal end and the ROI cut of a limb mesh (see :mod:`limbscan.measure`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.measure.frame import Axis, _to_frame, limb_frame
from limbscan.measure.meshes import _edge_keys
from limbscan.measure.sections import _clip_above, _plane_offset, _section, _section_figures

TIP_FIT_MM = (0.5, 3.0)
"""Depths below the highest vertex (mm) of the sections :func:`distal_height` fits."""


def distal_height(mesh_ax: trimesh.Trimesh, n_sections: int = 8) -> float:
    """Height of the distal end in the axial frame.

    The section area ``A(s)`` at depths ``s`` of :data:`TIP_FIT_MM` below the highest
    vertex is fitted by a quadratic (a spherical or ellipsoidal cap is exactly
    quadratic in ``s``) and its root nearest ``s = 0`` is the tip. Falls back to the
    highest vertex when a section is not a closed single region, the fit is not
    increasing, or the root lies more than 1 mm from the highest vertex."""
    z = mesh_ax.vertices[:, 2]
    zmax = float(z.max())
    lo, hi = TIP_FIT_MM
    if float(np.ptp(z)) < 4.0 * hi:
        return zmax
    near = (z[mesh_ax.faces] > zmax - hi - 1.0).any(axis=1)
    sub = trimesh.Trimesh(mesh_ax.vertices, mesh_ax.faces[near], process=False)
    depths = np.linspace(lo, hi, n_sections)
    areas = []
    for d in depths:
        section = _section(sub, zmax - float(d))
        if section.open_chains or len(section.loops) != 1:
            return zmax
        areas.append(_section_figures(section)[1])
    a = np.asarray(areas)
    if np.any(np.diff(a) <= 0):
        return zmax
    roots = np.roots(np.polyfit(depths, a, 2))
    roots = roots[np.abs(roots.imag) < 1e-9].real
    if len(roots) == 0:
        return zmax
    root = float(roots[np.argmin(np.abs(roots))])
    if not -1.0 <= root <= lo:
        return zmax
    return zmax - root


def _cut_height(mesh_ax: trimesh.Trimesh, roi: RoiSpec, T: np.ndarray, axis: str,
                zmax: float) -> float | None:
    """Height of the cut plane in the axial frame (None: the whole mesh is the ROI);
    ``zmax`` is the distal height."""
    z = mesh_ax.vertices[:, 2]
    zmin = float(z.min())
    span = zmax - zmin
    tol = 1e-6 * max(span, 1.0)
    if roi.length_mm is not None:
        cut = zmax - float(roi.length_mm)
        if cut < zmin - tol:
            raise InputError(f"ROI length {roi.length_mm:.1f} mm is longer than the limb "
                             f"({span:.1f} mm from its distal end to its lowest point)",
                             f"give a roi length of at most {span:.1f} mm")
        what = f"roi length {roi.length_mm:.1f} mm"
    elif roi.height_mm is not None:
        cut = float(roi.height_mm)
        what = f"roi height {roi.height_mm:.1f} mm"
    elif roi.landmark_mm is not None:
        p = T @ np.array([*map(float, roi.landmark_mm), 1.0])
        cut = float(p[2])
        what = f"landmark at height {cut:.1f} mm"
    else:
        cut = 0.0 if axis == "base-normal" else zmin
        if cut <= zmin + tol:
            return None
        what = "the base plane"
    if cut >= zmax - tol:
        raise InputError(f"no part of the mesh lies above the cut plane ({what}; the "
                         f"mesh spans heights {zmin:.1f} to {zmax:.1f} mm)",
                         "give a cut below the distal end (check the ROI and the axis)")
    if cut < zmin - tol:
        raise InputError(f"the ROI is longer than the limb: the cut plane ({what}) lies "
                         f"below the mesh's lowest point at {zmin:.1f} mm",
                         f"give a cut between {zmin:.1f} and {zmax:.1f} mm")
    if cut <= zmin + tol:
        return None
    return cut


def _check_closed(mesh: trimesh.Trimesh, what: str) -> None:
    if not mesh.is_watertight:
        _, keys = _edge_keys(mesh)
        _, counts = np.unique(keys, return_counts=True)
        n_open = int((counts == 1).sum())
        n_multi = int((counts > 2).sum())
        detail = f"{n_open} open edge(s)" + (f", {n_multi} non-manifold edge(s)"
                                              if n_multi else "")
        raise InputError(f"{what} is not watertight ({detail}): its volume is undefined",
                         "close the holes (e.g. 'limbscan run' stage smooth, or MeshLab "
                         "'close holes') or cut the ROI above them")
    if not mesh.is_winding_consistent:
        raise InputError(f"{what} has inconsistent face winding",
                         "re-orient the faces consistently (e.g. MeshLab 're-orient faces')")


def _place_cut(mesh: trimesh.Trimesh, roi: RoiSpec, axis: Axis, frame: np.ndarray | None
               ) -> tuple[np.ndarray, trimesh.Trimesh, float, float | None]:
    """The axial frame T, the mesh in it, its distal height and the cut plane's height
    (nudged off the vertices; None: the whole mesh is the ROI)."""
    T = limb_frame(mesh, axis) if frame is None else np.asarray(frame, dtype=np.float64)
    mesh_ax = _to_frame(mesh, T)
    zmax = distal_height(mesh_ax)
    cut = _cut_height(mesh_ax, roi, T, axis, zmax)
    if cut is not None:
        scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
        cut = _plane_offset(mesh_ax.vertices[:, 2], cut, scale)
    return T, mesh_ax, zmax, cut


@dataclass
class RoiCut:
    """The ROI of a mesh, in the axial frame."""

    mesh: trimesh.Trimesh
    """Watertight ROI mesh in the axial frame."""
    frame: np.ndarray
    cut_height_mm: float
    distal_height_mm: float
    n_cap_faces: int


def cut_roi_axial(mesh: trimesh.Trimesh, roi: RoiSpec, axis: Axis = "base-normal",
                  frame: np.ndarray | None = None) -> RoiCut:
    """Cut the ROI and keep it in the axial frame (see :func:`cut_roi`)."""
    T, mesh_ax, zmax, cut = _place_cut(mesh, roi, axis, frame)
    if cut is None:
        _check_closed(mesh_ax, "the mesh")
        roi_mesh, n_cap = mesh_ax, 0
        cut_h = float(mesh_ax.vertices[:, 2].min())
    else:
        cut_h = cut
        roi_mesh, n_cap = _clip_above(mesh_ax, cut_h)
        _check_closed(roi_mesh, f"the ROI above height {cut_h:.1f} mm")
    if roi_mesh.volume < 0:
        roi_mesh.invert()
    return RoiCut(roi_mesh, T, cut_h, zmax, n_cap)


def roi_vertex_mask(mesh: trimesh.Trimesh, roi: RoiSpec, axis: Axis = "base-normal",
                    frame: np.ndarray | None = None) -> np.ndarray:
    """Boolean per vertex: inside the ROI (at or above the cut plane). Unlike
    :func:`cut_roi_axial` the mesh need not be closed: this only places the cut.

    Raises :class:`InputError` for a ROI the mesh cannot hold (see :func:`cut_roi`)."""
    _, mesh_ax, _, cut = _place_cut(mesh, roi, axis, frame)
    z = mesh_ax.vertices[:, 2]
    if cut is None:
        return np.ones(len(z), bool)
    return np.asarray(z >= cut - 1e-6)


def cut_roi(mesh: trimesh.Trimesh, roi: RoiSpec, axis: Axis = "base-normal",
            frame: np.ndarray | None = None) -> trimesh.Trimesh:
    """The ROI part from the distal end to the cut plane, capped (watertight), in the
    *input mesh's coordinates*.

    Raises :class:`InputError` when nothing lies above the cut, when the ROI is longer
    than the limb, or when the part above the cut is not closed (holes)."""
    cut = cut_roi_axial(mesh, roi, axis, frame)
    out = cut.mesh.copy()
    if not np.allclose(cut.frame, np.eye(4)):
        out.apply_transform(np.linalg.inv(cut.frame))
    return out
