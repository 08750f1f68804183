"""Exact plane sections of a mesh in the axial frame, clipping above a plane and planar
caps (see :mod:`limbscan.measure`).

Sections are computed exactly from the triangles crossing the plane, chained through
shared edges (no floating-point vertex merging), so a perimeter is the exact length of
the mesh's section polygon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from limbscan.errors import InputError


# ---------------------------------------------------------------------------- sections
@dataclass
class _Section:
    """Closed loops of one plane section (axial frame), in the direction of the
    boundary half-edges of the part above the plane, plus each point's edge key."""

    loops: list[np.ndarray]
    keys: list[np.ndarray]
    open_chains: int


def _plane_offset(z: np.ndarray, height: float, scale: float, clearance: float = 0.0
                  ) -> float:
    """A plane height at or just beside ``height`` that hits no vertex.

    With ``clearance``, the plane is moved up by at most ``2 * clearance`` to the
    candidate height farthest from any vertex (at least ``clearance`` if possible)."""
    eps = max(scale, 1.0) * 1e-9
    if clearance > eps:
        best_h, best_d = height, -1.0
        for k in range(17):
            h = height + k * clearance / 8.0
            d = float(np.min(np.abs(z - h)))
            if d >= clearance:
                return h
            if d > best_d:
                best_h, best_d = h, d
        if best_d > eps:
            return best_h
    # nudge toward the middle of the mesh, so a plane at an end still cuts it
    sign = 1.0 if height <= 0.5 * (float(z.min()) + float(z.max())) else -1.0
    h = height
    for _ in range(8):
        if not np.any(np.abs(z - h) < eps):
            return h
        h += sign * 3.7 * eps
    return h


def _crossing(mesh: trimesh.Trimesh, height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces crossing the plane z = height, rolled so the odd vertex comes first.

    Returns (faces (m,3) rolled, odd_is_above (m,), index of faces)."""
    above = mesh.vertices[:, 2] > height
    fa = above[mesh.faces]
    n_above = fa.sum(1)
    idx = np.nonzero((n_above == 1) | (n_above == 2))[0]
    faces = mesh.faces[idx]
    fa = fa[idx]
    odd_above = n_above[idx] == 1
    # the odd vertex: the single above (n=1) or the single below (n=2)
    odd = np.where(odd_above, np.argmax(fa, axis=1), np.argmin(fa, axis=1))
    roll = (odd[:, None] + np.arange(3)[None, :]) % 3
    rolled = np.take_along_axis(faces, roll, axis=1)
    return rolled, odd_above, idx


def _edge_points(mesh: trimesh.Trimesh, a: np.ndarray, b: np.ndarray,
                 height: float) -> np.ndarray:
    """Intersections of edges (a, b) with z = height, computed from the sorted pair so
    both faces of an edge get the very same point."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    p, q = mesh.vertices[lo], mesh.vertices[hi]
    t = (height - p[:, 2]) / (q[:, 2] - p[:, 2])
    pts = p + t[:, None] * (q - p)
    pts[:, 2] = height
    return pts


def _section(mesh: trimesh.Trimesh, height: float) -> _Section:
    """Exact section of ``mesh`` (axial frame) by the plane z = height."""
    rolled, odd_above, _ = _crossing(mesh, height)
    if len(rolled) == 0:
        return _Section([], [], 0)
    n = np.int64(len(mesh.vertices))
    o, u, w = rolled[:, 0], rolled[:, 1], rolled[:, 2]
    key_ou = np.minimum(o, u) * n + np.maximum(o, u)
    key_ow = np.minimum(o, w) * n + np.maximum(o, w)
    # segment direction = boundary half-edge of the upper part
    start = np.where(odd_above, key_ou, key_ow)
    end = np.where(odd_above, key_ow, key_ou)
    all_keys = np.unique(np.concatenate([start, end]))
    pos = {int(k): i for i, k in enumerate(all_keys)}
    a = all_keys // n
    b = all_keys % n
    points = _edge_points(mesh, a, b, height)
    nxt: dict[int, int] = {}
    for s, e in zip(start.tolist(), end.tolist(), strict=True):
        if s in nxt:
            raise InputError(f"the mesh is not manifold at height {height:.2f} mm "
                             "(an edge is shared by more than two faces)",
                             "repair the mesh (e.g. MeshLab 'repair non manifold edges')")
        nxt[s] = e
    has_prev = set(nxt.values())
    # open chains first (their start has no predecessor), then closed loops
    starts = [s for s in nxt if s not in has_prev] + list(nxt)
    keys, open_chains = _walk_chains(nxt, starts)
    loops = [points[[pos[int(c)] for c in k]] for k in keys]
    return _Section(loops, keys, open_chains)


def _walk_chains(nxt: dict[int, int], starts: list[int]) -> tuple[list[np.ndarray], int]:
    """Follow ``nxt`` links from each start: the closed loops (as id arrays) and the
    number of chains that do not close."""
    loops: list[np.ndarray] = []
    open_chains = 0
    seen: set[int] = set()
    for s0 in starts:
        if s0 in seen:
            continue
        chain = [s0]
        seen.add(s0)
        cur = s0
        closed = False
        while cur in nxt:
            cur = nxt[cur]
            if cur == s0:
                closed = True
                break
            if cur in seen:
                break
            seen.add(cur)
            chain.append(cur)
        if closed:
            loops.append(np.array(chain, dtype=np.int64))
        else:
            open_chains += 1
    return loops, open_chains


def _signed_area(loop: np.ndarray) -> float:
    x, y = loop[:, 0], loop[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _loop_length(loop: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(loop, -1, axis=0) - loop, axis=1).sum())


def _nest(loops: list[np.ndarray]) -> list[tuple[int, list[int]]]:
    """Group loops into (outer, [holes]) by containment (even/odd nesting depth)."""
    from shapely.geometry import Point, Polygon

    polys = [Polygon(lp[:, :2]) for lp in loops]
    areas = [abs(_signed_area(lp)) for lp in loops]
    parents: list[list[int]] = []
    for i, lp in enumerate(loops):
        pt = Point(*lp[0, :2])
        containing = [j for j in range(len(loops))
                      if j != i and areas[j] > areas[i] and polys[j].buffer(0).contains(pt)]
        parents.append(containing)
    groups: dict[int, list[int]] = {}
    for i, containing in enumerate(parents):
        if len(containing) % 2 == 0:
            groups.setdefault(i, [])
    for i, containing in enumerate(parents):
        if len(containing) % 2 == 1:
            outer = min(containing, key=lambda j: areas[j])
            groups.setdefault(outer, []).append(i)
    return list(groups.items())


def _section_figures(section: _Section) -> tuple[float, float, float, float]:
    """Perimeter, area, ML width, AP width of a closed section."""
    perimeter = sum(_loop_length(lp) for lp in section.loops)
    area = 0.0
    for outer, holes in _nest(section.loops):
        area += abs(_signed_area(section.loops[outer]))
        area -= sum(abs(_signed_area(section.loops[h])) for h in holes)
    pts = np.concatenate(section.loops)
    return perimeter, area, float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1]))



def section_loops(mesh_ax: trimesh.Trimesh, height_mm: float) -> list[np.ndarray]:
    """Closed section loops (k, 3) of an axial-frame mesh at a height (for drawing)."""
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    return _section(mesh_ax, _plane_offset(mesh_ax.vertices[:, 2], height_mm, scale)).loops



# ---------------------------------------------------------------------------- clipping
def _cap_faces(loops: list[np.ndarray], ids: list[np.ndarray]) -> np.ndarray:
    """Planar cap triangles over closed loops (points (k, 3), vertex ids (k,)) given in
    the direction of the boundary half-edges they close.

    Triangulated by manifold3d's robust polygon triangulation (outer loops and holes by
    winding, on the loops' own points, no new vertices); every triangle runs the
    boundary edges the other way, so the result is watertight."""
    import manifold3d

    if not loops:
        return np.zeros((0, 3), np.int64)
    areas = [_signed_area(lp) for lp in loops]
    outer_sign = np.sign(areas[int(np.argmax(np.abs(areas)))])
    if outer_sign > 0:  # outer loops CCW already: triangles follow the loops, flip them
        polys = [np.ascontiguousarray(lp[:, :2], dtype=np.float64) for lp in loops]
        order = [np.asarray(i) for i in ids]
    else:  # reverse the loops for the triangulator: triangles then oppose the half-edges
        polys = [np.ascontiguousarray(lp[::-1, :2], dtype=np.float64) for lp in loops]
        order = [np.asarray(i)[::-1] for i in ids]
    tri = np.asarray(manifold3d.triangulate(polys), dtype=np.int64).reshape(-1, 3)
    flat = np.concatenate(order)
    faces = flat[tri]
    if outer_sign > 0:
        faces = faces[:, ::-1]
    return faces


def _clip_above(mesh: trimesh.Trimesh, height: float, require_closed: bool = True,
                cap: bool = True) -> tuple[trimesh.Trimesh, int]:
    """The part of ``mesh`` (axial frame) above z = height, capped with a planar
    polygon triangulated on the section's own points. Returns (mesh, cap face count).

    Open section chains (a hole reaching the plane) are an error, or left open when
    ``require_closed`` is False. ``cap=False`` leaves the cut open."""

    section = _section(mesh, height)
    if section.open_chains and require_closed:
        raise InputError(f"the mesh has a hole that reaches the cut plane at height "
                         f"{height:.2f} mm ({section.open_chains} open section chain(s))",
                         "close the holes in the mesh (e.g. MeshLab 'close holes') or cut "
                         "elsewhere")
    V = mesh.vertices
    nv = len(V)
    above = V[:, 2] > height
    fa = above[mesh.faces]
    keep = mesh.faces[fa.all(1)]
    rolled, odd_above, _ = _crossing(mesh, height)
    n = np.int64(nv)
    o, u, w = rolled[:, 0], rolled[:, 1], rolled[:, 2]
    key_ou = np.minimum(o, u) * n + np.maximum(o, u)
    key_ow = np.minimum(o, w) * n + np.maximum(o, w)
    all_keys = np.unique(np.concatenate([key_ou, key_ow])) if len(rolled) else \
        np.zeros(0, np.int64)
    new_pts = _edge_points(mesh, all_keys // n, all_keys % n, height) if len(all_keys) else \
        np.zeros((0, 3))

    def new_index(k: np.ndarray) -> np.ndarray:
        return nv + np.searchsorted(all_keys, k)

    p_ou, p_ow = new_index(key_ou), new_index(key_ow)
    one = odd_above
    tri1 = np.stack([o[one], p_ou[one], p_ow[one]], axis=1)
    two = ~odd_above
    tri2a = np.stack([p_ou[two], u[two], w[two]], axis=1)
    tri2b = np.stack([p_ou[two], w[two], p_ow[two]], axis=1)
    faces = np.concatenate([keep, tri1, tri2a, tri2b]).astype(np.int64)
    vertices = np.concatenate([V, new_pts])
    cap_faces = _cap_faces(section.loops, [new_index(k) for k in section.keys]) \
        if cap else np.zeros((0, 3), np.int64)
    out = trimesh.Trimesh(vertices=vertices, faces=np.concatenate([faces, cap_faces]),
                          process=False)
    used = np.zeros(len(vertices), bool)
    used[out.faces] = True
    out.update_vertices(used)
    return out, len(cap_faces)
