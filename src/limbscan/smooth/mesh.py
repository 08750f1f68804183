"""Stage F's mesh work: clean-up, base removal and surface-preserving smoothing.

The raw dense mesh (millimetres, marker frame, z up from the base) may hold the base
plate, bits of the floor and floating fragments. :func:`smooth_limb`:

1. cleans it with PyMeshLab (duplicate/null faces, unreferenced vertices,
   non-manifold edges and vertices) and closes holes of at most
   ``max_hole_edges`` edges;
2. removes everything below ``z = base_margin_mm`` (an exact planar cut, the rim
   kept open), then the connected pieces with fewer than ``min_component_fraction``
   of the faces;
3. splits edges longer than ``refine_edge_mm`` (PyMeshLab midpoint subdivision:
   the surface does not move, but the Laplacian's shrinkage, which grows with the
   square of the edge length, becomes negligible);
4. applies PyMeshLab's surface-preserving Laplacian smoothing
   (``apply_coord_laplacian_smoothing_surface_preserving``, paper: 20 iterations,
   90 degrees) to every vertex but those of the open rim, so the rim stays in its
   plane;
5. moves the vertices back along their normals by the low-pass of the smoothing's
   normal displacement (``restore_radius_mm``): the Laplacian's shrinkage of curved
   skin is undone, the removed noise stays removed (:func:`restore_shrinkage`);
6. closes the rim with a planar cap on its own vertices, so the limb is watertight
   and measurement can cap it at any ROI cut.

PyMeshLab's OpenMP threads busy-wait on small shared machines; ``limbscan``
sets ``OMP_WAIT_POLICY=PASSIVE`` before it is imported.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from limbscan.config import SmoothConfig
from limbscan.errors import StageError
from limbscan.measure.meshes import boundary_loops, cap_planar_holes, close_below
from limbscan.meshio import clean_mesh

log = logging.getLogger(__name__)


@dataclass
class SmoothResult:
    mesh: trimesh.Trimesh
    """The smoothed limb (mm, marker frame)."""
    report: dict[str, Any] = field(default_factory=dict)


def _meshset(mesh: trimesh.Trimesh) -> Any:
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(mesh.vertices, dtype=np.float64),
                               face_matrix=np.asarray(mesh.faces, dtype=np.int32)))
    return ms


def _from_meshset(ms: Any) -> trimesh.Trimesh:
    m = ms.current_mesh()
    return trimesh.Trimesh(vertices=np.array(m.vertex_matrix(), dtype=np.float64),
                           faces=np.array(m.face_matrix(), dtype=np.int64), process=False)


def _mesh_stats(mesh: trimesh.Trimesh) -> dict[str, Any]:
    return {"vertices": len(mesh.vertices), "faces": len(mesh.faces),
            "watertight": bool(mesh.is_watertight)}


def clean(mesh: trimesh.Trimesh, max_hole_edges: int) -> trimesh.Trimesh:
    """PyMeshLab clean-up and closing of small holes."""
    import pymeshlab

    ms = _meshset(mesh)
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    ms.meshing_repair_non_manifold_edges(method="Remove Faces")
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_remove_unreferenced_vertices()
    if max_hole_edges > 0:
        try:
            ms.meshing_close_holes(maxholesize=int(max_hole_edges), newfaceselected=False)
        except pymeshlab.PyMeshLabException as exc:  # non-manifold leftovers
            log.warning("closing small holes failed (%s); continuing without", exc)
    return clean_mesh(_from_meshset(ms))


def remove_small_components(mesh: trimesh.Trimesh, min_fraction: float) -> trimesh.Trimesh:
    if min_fraction <= 0:
        return mesh
    ms = _meshset(mesh)
    ms.meshing_remove_connected_component_by_face_number(
        mincomponentsize=max(1, int(min_fraction * len(mesh.faces))), removeunref=True)
    return _from_meshset(ms)


def refine(mesh: trimesh.Trimesh, max_edge_mm: float, max_iterations: int = 2
           ) -> trimesh.Trimesh:
    """Midpoint subdivision of the edges longer than ``max_edge_mm`` (the surface is
    unchanged; each pass halves them; at most ``max_iterations`` passes, i.e. 16x the
    faces)."""
    import pymeshlab

    ms = _meshset(mesh)
    ms.meshing_surface_subdivision_midpoint(iterations=max_iterations,
                                            threshold=pymeshlab.PureValue(float(max_edge_mm)))
    return _from_meshset(ms)


def laplacian_surface_preserving(mesh: trimesh.Trimesh, iterations: int, angle_deg: float
                                 ) -> trimesh.Trimesh:
    """PyMeshLab's surface-preserving Laplacian smoothing (a vertex move is undone where
    a face normal would turn by more than ``angle_deg``); the vertices of open borders
    stay where they are."""
    if iterations <= 0:
        return mesh
    ms = _meshset(mesh)
    ms.compute_selection_from_mesh_border()
    ms.apply_selection_inverse(invverts=True, invfaces=True)
    ms.apply_coord_laplacian_smoothing_surface_preserving(
        angledeg=float(angle_deg), iterations=int(iterations), selection=True)
    return _from_meshset(ms)


def restore_shrinkage(before: np.ndarray, mesh: trimesh.Trimesh, radius_mm: float
                      ) -> tuple[trimesh.Trimesh, dict[str, float]]:
    """Undo the slowly varying part of a smoothing's normal displacement.

    ``before`` holds the vertices before smoothing (same topology as ``mesh``). The
    signed normal displacement ``d`` of every vertex is low-passed with a screened
    Poisson filter, ``(I + t L) f = d`` on the mesh graph (``L`` the graph Laplacian,
    ``t = (radius / mean edge)^2``, a kernel about ``radius_mm`` wide), solved with
    scipy's conjugate gradients; each vertex then moves by ``f`` along its normal.
    Open-border vertices (the base-cut rim) stay where they are.
    """
    from scipy import sparse
    from scipy.sparse.linalg import cg

    n = len(mesh.vertices)
    normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    d = np.einsum("ij,ij->i", before - mesh.vertices, normals)
    edges = np.asarray(mesh.edges_unique)
    h = float(np.mean(mesh.edges_unique_length))
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adj = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    lap = sparse.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
    t = (float(radius_mm) / max(h, 1e-9)) ** 2
    system = (sparse.identity(n, format="csr") + t * lap).tocsr()
    f, info = cg(system, d, rtol=1e-8, maxiter=2000)
    if info != 0:
        log.warning("shrinkage restoration: conjugate gradients stopped after %d "
                    "iterations without converging", info)
    loops, _ = boundary_loops(mesh)
    if loops:
        f[np.concatenate(loops)] = 0.0
    out = trimesh.Trimesh(vertices=mesh.vertices + f[:, None] * normals,
                          faces=np.asarray(mesh.faces), process=False)
    return out, {"radius_mm": float(radius_mm), "mean_mm": float(f.mean()),
                 "max_abs_mm": float(np.abs(f).max()) if n else 0.0,
                 "cg_converged": bool(info == 0)}


def _ragged_bottom(mesh: trimesh.Trimesh, cut_h: float) -> float | None:
    """Highest point of the open boundary loops in the lowest quarter of the limb that
    do not lie in the cut plane (None when every such loop is the flat cut rim)."""
    loops, _ = boundary_loops(mesh)
    z = mesh.vertices[:, 2]
    zmin, zmax = float(z.min()), float(z.max())
    tol = 1e-6 * max(1.0, zmax - zmin)
    low = [lp for lp in loops if float(z[lp].min()) <= zmin + 0.25 * (zmax - zmin)]
    ragged = [lp for lp in low if float(np.ptp(z[lp])) > tol or abs(float(z[lp[0]]) - cut_h) > tol]
    if not ragged:
        return None
    return max(float(z[lp].max()) for lp in ragged)


def smooth_limb(raw: trimesh.Trimesh, config: SmoothConfig) -> SmoothResult:
    """Clean, cut at the base, smooth and close the limb (see the module docstring)."""
    report: dict[str, Any] = {"input": _mesh_stats(raw)}
    timings: dict[str, float] = {}
    t = time.perf_counter()
    mesh = clean(raw, config.max_hole_edges)
    timings["clean_s"] = time.perf_counter() - t
    report["cleaned"] = _mesh_stats(mesh)

    t = time.perf_counter()
    z = mesh.vertices[:, 2]
    if float(z.max()) <= config.base_margin_mm:
        raise StageError("smooth", f"no part of the mesh lies above the base margin "
                         f"(z = {config.base_margin_mm} mm; mesh top at {float(z.max()):.1f} mm)",
                         "check that the dense mesh is in the marker frame (z up from the "
                         "base) and that the limb was reconstructed")
    mesh, _ = close_below(mesh, config.base_margin_mm, require_closed=False, cap=False)
    rim = mesh.vertices[:, 2].min() if len(mesh.vertices) else config.base_margin_mm
    cut_h = float(rim)
    mesh = remove_small_components(mesh, config.min_component_fraction)
    if len(mesh.faces) == 0:
        raise StageError("smooth", "nothing is left above the base after removing small pieces",
                         "lower smooth.min_component_fraction or check the dense mesh")
    # A dense mesh that stops short of the base ends in an open, ragged rim: cut the
    # limb flat just above the rim's highest point so that it can be capped.
    rim_top = _ragged_bottom(mesh, cut_h)
    if rim_top is not None:
        edge = float(np.median(mesh.edges_unique_length))
        log.warning("the dense mesh is open at its bottom up to z = %.1f mm (not down to "
                    "the base); the limb is cut flat there", rim_top)
        mesh, _ = close_below(mesh, rim_top + 0.5 * edge, require_closed=False, cap=False)
        mesh = remove_small_components(mesh, config.min_component_fraction)
        cut_h = float(mesh.vertices[:, 2].min())
        report["open_bottom_up_to_mm"] = rim_top
    timings["cut_s"] = time.perf_counter() - t
    report["above_base"] = _mesh_stats(mesh) | {"cut_height_mm": cut_h}

    if config.refine_edge_mm is not None and config.refine_edge_mm > 0:
        t = time.perf_counter()
        mesh = refine(mesh, config.refine_edge_mm)
        timings["refine_s"] = time.perf_counter() - t
        report["refined"] = _mesh_stats(mesh)

    t = time.perf_counter()
    before = mesh.vertices.copy() if len(mesh.vertices) else np.zeros((0, 3))
    n_before = len(mesh.vertices)
    mesh = laplacian_surface_preserving(mesh, config.iterations, config.angle_deg)
    timings["smooth_s"] = time.perf_counter() - t
    same_topology = len(mesh.vertices) == n_before and n_before > 0
    if same_topology and config.restore_radius_mm and config.iterations > 0:
        t = time.perf_counter()
        mesh, report["restore"] = restore_shrinkage(before, mesh, config.restore_radius_mm)
        timings["restore_s"] = time.perf_counter() - t
    if same_topology:
        disp = np.linalg.norm(mesh.vertices - before, axis=1)
        report["displacement_mm"] = {"mean": float(disp.mean()), "p95": float(np.quantile(disp, 0.95)),
                                     "max": float(disp.max())}

    # close the rim left by the base cut (its vertices did not move)
    mesh, n_cap = cap_planar_holes(mesh, cut_h, tol_mm=1e-6 * max(1.0, float(mesh.scale)))
    report["cap_faces"] = n_cap
    report["output"] = _mesh_stats(mesh)
    report["timings"] = {k: round(v, 3) for k, v in timings.items()}
    if mesh.is_watertight:
        report["volume_ml"] = float(mesh.volume) / 1000.0
    else:
        loops, bad = boundary_loops(mesh)
        report["output"]["boundary_loops"] = len(loops) + bad
        log.warning("the smoothed limb is not watertight (%d open boundary loop(s))",
                    len(loops) + bad)
    return SmoothResult(mesh, report)
