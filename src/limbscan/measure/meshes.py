"""Triangle meshes: their boundary loops, the cut below a
plane and planar caps of holes (used by stages smooth and measure)."""

from __future__ import annotations

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.measure.sections import _cap_faces, _clip_above, _plane_offset, _walk_chains


# ---------------------------------------------------------------------------- edges
def _edge_keys(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Directed face edges (3F, 2) and an int64 key per undirected edge."""
    f = np.asarray(mesh.faces, dtype=np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = np.int64(max(len(mesh.vertices), 1))
    keys = directed.min(1) * n + directed.max(1)
    return directed, keys


def _edge_use(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Directed face edges and how many faces use each one's undirected edge."""
    directed, keys = _edge_keys(mesh)
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return directed, counts[inv.ravel()]


def _boundary_vertices(mesh: trimesh.Trimesh) -> np.ndarray:
    directed, use = _edge_use(mesh)
    return np.unique(directed[use == 1])


def close_below(mesh: trimesh.Trimesh, height_mm: float, require_closed: bool = False,
                cap: bool = True) -> tuple[trimesh.Trimesh, int]:
    """Remove everything of ``mesh`` (marker frame) below ``z = height_mm`` and close the
    cut's closed section loops with planar caps (used by stage smooth to drop the base
    plate). Returns (mesh, number of cap faces)."""
    z = mesh.vertices[:, 2]
    if float(z.max()) <= height_mm:
        raise InputError(f"no part of the mesh lies above z = {height_mm:.1f} mm",
                         "check that the mesh is in the marker frame (z up from the base)")
    if float(z.min()) >= height_mm:
        return mesh.copy(), 0
    scale = float(np.ptp(mesh.vertices, axis=0).max())
    # keep the cut a quarter edge away from vertices: no sliver triangles at the rim
    edge = float(np.median(mesh.edges_unique_length))
    h = _plane_offset(z, height_mm, scale, clearance=0.25 * edge)
    return _clip_above(mesh, h, require_closed, cap)


def boundary_loops(mesh: trimesh.Trimesh) -> tuple[list[np.ndarray], int]:
    """Closed loops of boundary half-edges (vertex ids, in the faces' direction) and the
    number of open (non-manifold) chains."""
    directed, use = _edge_use(mesh)
    half = directed[use == 1]
    nxt: dict[int, int] = {}
    bad = 0
    for a, b in half.tolist():
        if a in nxt:
            bad += 1
        nxt[a] = b
    loops, open_chains = _walk_chains(nxt, list(nxt))
    return loops, bad + open_chains


def cap_planar_holes(mesh: trimesh.Trimesh, height_mm: float, tol_mm: float
                     ) -> tuple[trimesh.Trimesh, int]:
    """Close every boundary loop lying in the plane z = height_mm (within ``tol_mm``)
    with a planar cap on its own vertices. Returns (mesh, number of cap faces)."""
    loops, _ = boundary_loops(mesh)
    z = mesh.vertices[:, 2]
    flat = [lp for lp in loops if len(lp) >= 3 and np.all(np.abs(z[lp] - height_mm) <= tol_mm)]
    if not flat:
        return mesh.copy(), 0
    faces = _cap_faces([mesh.vertices[lp] for lp in flat], flat)
    out = trimesh.Trimesh(mesh.vertices.copy(), np.concatenate([mesh.faces, faces]),
                          process=False)
    return out, len(faces)
