"""Clinical measurements of a limb mesh: ROI volume, surface area and axial slices.

Everything here works in millimetres on a triangle mesh (any STL/PLY/OBJ).

Axial frame
    :func:`limb_frame` returns a 4x4 transform from the mesh's coordinates into an
    *axial frame* whose z axis is the limb axis, pointing from the proximal end (the
    base) toward the distal end; the distal end is the end farthest from the base.

    ``"base-normal"`` (default): the mesh is in the marker frame (z up from the
    marker plane), and the axial frame *is* the marker frame (identity transform).
    Heights are heights above the marker plane; x (medio-lateral width) and y
    (antero-posterior width) are the marker frame's x and y.

    ``"principal"``: for meshes without a base (CT, other scanners). z is the
    principal axis of the surface (area-weighted, largest spread); the proximal end is
    the end holding the mesh's open rim if it has one, otherwise the wider end. x and
    y are the second and third principal axes (right-handed), the origin's x, y is the
    surface centroid and z = 0 is the mesh's most proximal vertex, so heights are
    measured from the proximal end.

Heights
    Every ``height_mm`` (slice heights, the cut height, the distal height) is a z
    coordinate in the axial frame. The distal end is at ``distal_height_mm``: where
    the section area, fitted by a quadratic over the sections 0.5 to 3 mm below the
    mesh's highest vertex, extrapolates to zero (exact for spherical and ellipsoidal
    caps; one stray or smoothed tip vertex does not move the ROI and its slices), or
    the highest vertex when that fit is ill-posed (:func:`distal_height`). Pass
    ``frame=`` to use one mesh's frame for another (e.g. a registered test mesh
    measured in its reference's frame) so that heights mean the same plane on both.

ROI (``limbscan.inputs.RoiSpec``)
    From the distal end down to a cut plane perpendicular to the axis:
    ``length_mm`` -> cut at ``distal - length_mm``; ``height_mm`` -> cut at that
    height (above the base for ``base-normal``); ``landmark_mm`` -> cut through that
    point (mesh coordinates); none -> cut at the base plane z = 0 (``base-normal``) or
    at the proximal end (``principal``), or the whole mesh if it lies above. The ROI
    part is closed by a planar cap triangulated on the exact section polygon (no new
    vertices), so it is watertight whenever the mesh is closed above the cut.

Figures
    ``volume_ml`` (ROI volume, mL = cm^3), ``surface_area_cm2`` (limb surface inside
    the ROI, *without* the cap), ``roi_length_mm`` (distal end to cut), and
    ``n_slices`` slices at the centres of ``n_slices`` equal intervals of the ROI
    (never at its ends): perimeter of the section contour (sum over its loops), its
    enclosed area, and its extents along x (ML) and y (AP) of the axial frame.

Sections are computed exactly from the triangles crossing the plane, chained through
shared edges (no floating-point vertex merging), so a perimeter is the exact length of
the mesh's section polygon.
"""

from __future__ import annotations

import csv
import io
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec

log = logging.getLogger(__name__)

Axis = Literal["base-normal", "principal"]
AXES: tuple[str, ...] = ("base-normal", "principal")
MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off", ".glb", ".gltf")


# ---------------------------------------------------------------------------- results
@dataclass(frozen=True)
class SliceMeasurement:
    """One axial slice (all in the axial frame, mm)."""

    height_mm: float
    """Height of the slice plane: z in the axial frame (see the module docstring)."""
    perimeter_mm: float
    """Length of the section contour (all its loops)."""
    area_mm2: float
    """Area enclosed by the section (outer loops minus holes)."""
    width_ml_mm: float
    """Medio-lateral width: extent of the section along the axial frame's x axis."""
    width_ap_mm: float
    """Antero-posterior width: extent of the section along the axial frame's y axis."""

    def to_json(self) -> dict[str, float]:
        return {"height_mm": self.height_mm, "perimeter_mm": self.perimeter_mm,
                "area_mm2": self.area_mm2, "width_ml_mm": self.width_ml_mm,
                "width_ap_mm": self.width_ap_mm}


@dataclass(frozen=True)
class Measurements:
    """The clinical figures of one mesh's ROI."""

    volume_ml: float
    """ROI volume in millilitres (cm^3)."""
    surface_area_cm2: float
    """Area of the limb surface inside the ROI (the cap excluded), cm^2."""
    roi_length_mm: float
    """Length of the ROI along the axis, distal end to cut plane."""
    slices: list[SliceMeasurement]
    """Slices at the centres of equal intervals of the ROI, proximal to distal."""
    cut_height_mm: float = 0.0
    """Height of the cut plane in the axial frame."""
    distal_height_mm: float = 0.0
    """Height of the distal end in the axial frame."""
    cap_area_cm2: float = 0.0
    """Area of the planar cap that closes the ROI at the cut (0 for a whole closed mesh)."""
    axis: str = "base-normal"
    """The axis choice the axial frame came from."""
    frame: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())
    """4x4 transform from mesh coordinates into the axial frame."""

    def to_json(self) -> dict[str, Any]:
        return {
            "volume_ml": self.volume_ml,
            "surface_area_cm2": self.surface_area_cm2,
            "roi_length_mm": self.roi_length_mm,
            "slices": [s.to_json() for s in self.slices],
            "cut_height_mm": self.cut_height_mm,
            "distal_height_mm": self.distal_height_mm,
            "cap_area_cm2": self.cap_area_cm2,
            "axis": self.axis,
            "frame": self.frame,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Measurements:
        slices = [SliceMeasurement(**{k: float(s[k]) for k in (
            "height_mm", "perimeter_mm", "area_mm2", "width_ml_mm", "width_ap_mm")})
            for s in data["slices"]]
        return cls(volume_ml=float(data["volume_ml"]),
                   surface_area_cm2=float(data["surface_area_cm2"]),
                   roi_length_mm=float(data["roi_length_mm"]), slices=slices,
                   cut_height_mm=float(data.get("cut_height_mm", 0.0)),
                   distal_height_mm=float(data.get("distal_height_mm", 0.0)),
                   cap_area_cm2=float(data.get("cap_area_cm2", 0.0)),
                   axis=str(data.get("axis", "base-normal")),
                   frame=data.get("frame", np.eye(4).tolist()))

    def to_csv(self) -> str:
        """One row per slice, with the ROI figures repeated on each row."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["slice", "height_mm", "perimeter_mm", "area_mm2", "width_ml_mm",
                         "width_ap_mm", "volume_ml", "surface_area_cm2", "roi_length_mm"])
        for i, s in enumerate(self.slices, 1):
            writer.writerow([i, f"{s.height_mm:.3f}", f"{s.perimeter_mm:.3f}",
                             f"{s.area_mm2:.2f}", f"{s.width_ml_mm:.3f}", f"{s.width_ap_mm:.3f}",
                             f"{self.volume_ml:.4f}", f"{self.surface_area_cm2:.4f}",
                             f"{self.roi_length_mm:.3f}"])
        return buf.getvalue()


# ---------------------------------------------------------------------------- loading
def load_mesh(path: Path) -> trimesh.Trimesh:
    """Read a triangle mesh (STL/PLY/OBJ...), merged and cleaned of degenerate faces.

    Raises a one-line :class:`InputError` for a missing, unreadable or empty file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file {path} does not exist",
                         "give the path of an STL, PLY or OBJ mesh in millimetres")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format '{path.suffix}'",
                         f"convert it to one of {', '.join(s[1:] for s in MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on broken files
        raise InputError(f"could not read mesh {path}: {type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]}",
                         "check that the file is a complete STL/PLY/OBJ mesh") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(f"mesh {path} holds no triangles",
                         "give a triangle mesh (a point cloud cannot be measured)")
    return clean_mesh(loaded)


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop faces with repeated vertices and duplicate faces,
    and make the winding consistent where it is not."""
    mesh = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                           faces=np.asarray(mesh.faces, dtype=np.int64), process=True)
    f = mesh.faces
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    mesh.update_faces(ok)
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


# ---------------------------------------------------------------------------- frames
def _surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted centroid and covariance of the surface (triangle centroids)."""
    w = np.asarray(mesh.area_faces)
    c = np.asarray(mesh.triangles_center)
    centroid = (w[:, None] * c).sum(0) / w.sum()
    d = c - centroid
    cov = (w[:, None, None] * np.einsum("ni,nj->nij", d, d)).sum(0) / w.sum()
    return centroid, cov


def limb_frame(mesh: trimesh.Trimesh, axis: Axis = "base-normal") -> np.ndarray:
    """4x4 transform from mesh coordinates into the axial frame (module docstring)."""
    if axis == "base-normal":
        return np.eye(4)
    if axis != "principal":
        raise InputError(f"unknown limb axis '{axis}'", f"use one of {', '.join(AXES)}")
    centroid, cov = _surface_moments(mesh)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    ez, ex = evecs[:, order[0]], evecs[:, order[1]]
    proj = (mesh.vertices - centroid) @ ez
    lo, hi = float(proj.min()), float(proj.max())
    # Proximal end: where the open rim is, else the wider end.
    boundary = _boundary_vertices(mesh)
    if len(boundary):
        rim = float(np.mean(proj[boundary]))
        proximal_low = rim < 0.5 * (lo + hi)
    else:
        radial = np.linalg.norm((mesh.vertices - centroid) - np.outer(proj, ez), axis=1)
        band = 0.15 * (hi - lo)
        low_w = float(np.mean(radial[proj <= lo + band]))
        high_w = float(np.mean(radial[proj >= hi - band]))
        proximal_low = low_w >= high_w
    if not proximal_low:
        ez, ex = -ez, -ex
    ey = np.cross(ez, ex)
    R = np.stack([ex, ey, ez])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centroid
    zmin = float(((mesh.vertices @ R.T) + T[:3, 3])[:, 2].min())
    T[2, 3] -= zmin
    return T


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


def _to_frame(mesh: trimesh.Trimesh, T: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    if not np.allclose(T, np.eye(4)):
        out.apply_transform(T)
    return out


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


def slice_heights(cut_height_mm: float, distal_height_mm: float, n_slices: int
                  ) -> list[float]:
    """Centres of ``n_slices`` equal intervals between the cut and the distal end."""
    if n_slices < 1:
        raise InputError(f"the number of slices must be at least 1, got {n_slices}")
    step = (distal_height_mm - cut_height_mm) / n_slices
    return [cut_height_mm + (i + 0.5) * step for i in range(n_slices)]


def _slices_axial(mesh_ax: trimesh.Trimesh, heights: Sequence[float]) -> list[SliceMeasurement]:
    out = []
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    for h in heights:
        hh = _plane_offset(mesh_ax.vertices[:, 2], float(h), scale)
        section = _section(mesh_ax, hh)
        if section.open_chains:
            raise InputError(f"the section at height {h:.2f} mm is not closed (the mesh "
                             f"has a hole there)", "close the mesh's holes first")
        if not section.loops:
            raise InputError(f"the mesh has no section at height {h:.2f} mm",
                             "give heights between the cut and the distal end")
        per, area, ml, ap = _section_figures(section)
        out.append(SliceMeasurement(float(h), per, area, ml, ap))
    return out


def slice_perimeters(mesh: trimesh.Trimesh, heights_mm: Sequence[float],
                     axis: Axis = "base-normal", frame: np.ndarray | None = None
                     ) -> list[SliceMeasurement]:
    """Sections of ``mesh`` at the given heights of the axial frame (``frame`` if given,
    else ``limb_frame(mesh, axis)``)."""
    T = limb_frame(mesh, axis) if frame is None else np.asarray(frame, dtype=np.float64)
    return _slices_axial(_to_frame(mesh, T), heights_mm)


def measure_mesh(mesh: trimesh.Trimesh, roi: RoiSpec, n_slices: int = 10,
                 axis: Axis = "base-normal", frame: np.ndarray | None = None
                 ) -> Measurements:
    """ROI volume, surface area, length and ``n_slices`` axial slices of ``mesh``."""
    cut = cut_roi_axial(mesh, roi, axis, frame)
    return measure_cut(cut, n_slices, axis)


def measure_cut(cut: RoiCut, n_slices: int = 10, axis: str = "base-normal") -> Measurements:
    """The figures of an already cut ROI."""
    m = cut.mesh
    heights = slice_heights(cut.cut_height_mm, cut.distal_height_mm, n_slices)
    slices = _slices_axial(m, heights)
    cap_area = float(m.area_faces[len(m.faces) - cut.n_cap_faces:].sum()) \
        if cut.n_cap_faces else 0.0
    volume = float(m.volume)
    if not math.isfinite(volume) or volume <= 0:
        raise InputError(f"the ROI has no positive volume ({volume:.3g} mm^3)",
                         "check the mesh's face orientation and units (mm)")
    return Measurements(
        volume_ml=volume / 1000.0,
        surface_area_cm2=(float(m.area) - cap_area) / 100.0,
        roi_length_mm=cut.distal_height_mm - cut.cut_height_mm,
        slices=slices,
        cut_height_mm=cut.cut_height_mm,
        distal_height_mm=cut.distal_height_mm,
        cap_area_cm2=cap_area / 100.0,
        axis=axis,
        frame=np.asarray(cut.frame).tolist(),
    )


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


# ---------------------------------------------------------------------------- figure
def _view(points: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Orthographic view: (u right, v up, depth toward the viewer)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    right = np.array([-math.sin(a), math.cos(a), 0.0])
    toward = np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e), math.sin(e)])
    up = np.cross(toward, right)
    return np.stack([points @ right, points @ up, points @ toward], axis=-1)


def section_loops(mesh_ax: trimesh.Trimesh, height_mm: float) -> list[np.ndarray]:
    """Closed section loops (k, 3) of an axial-frame mesh at a height (for drawing)."""
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    return _section(mesh_ax, _plane_offset(mesh_ax.vertices[:, 2], height_mm, scale)).loops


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
