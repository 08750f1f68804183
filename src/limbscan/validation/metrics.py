"""Surface accuracy metrics between an aligned test mesh and a reference (paper 2.2.4).

* radial error: for each reference vertex in the ROI, the signed distance along the
  reference's outward vertex normal to the test surface (positive = test outside
  the reference), found by casting rays both ways with Open3D's RaycastingScene;
* MRE (mean), RMSE and IQR of the radial errors;
* Hausdorff distance: the symmetric maximum of closest-point distances (reference
  ROI vertices to the test surface, and test vertices that project into the
  reference ROI to the reference surface);
* MAE: mean angle between the reference vertex normal and the test surface normal
  (interpolated from its vertex normals) at the radial hit point, in degrees.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
import trimesh

log = logging.getLogger(__name__)

RAY_EPS_MM = 0.05
"""Rays start this far behind the reference vertex, so coincident surfaces still hit."""


def _tensor(array: np.ndarray) -> o3d.core.Tensor:
    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(array))


class Surface:
    """A triangle mesh in an Open3D ray-casting scene (coordinates centred on ``origin``
    so the scene's float32 keeps ~1e-5 mm precision)."""

    def __init__(self, mesh: trimesh.Trimesh, origin: np.ndarray) -> None:
        self.mesh = mesh
        self.origin = np.asarray(origin, dtype=np.float64)
        self.scene = o3d.t.geometry.RaycastingScene()
        verts = (np.asarray(mesh.vertices, dtype=np.float64) - self.origin).astype(np.float32)
        self.scene.add_triangles(_tensor(verts), _tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        self.vertex_normals = np.asarray(mesh.vertex_normals, dtype=np.float64)

    def _local(self, points: np.ndarray) -> o3d.core.Tensor:
        return _tensor((np.asarray(points, dtype=np.float64) - self.origin).astype(np.float32))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point to the surface."""
        return np.asarray(self.scene.compute_distance(self._local(points)).numpy(), dtype=np.float64)

    def closest_faces(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the closest triangle and the distance, per point."""
        ans = self.scene.compute_closest_points(self._local(points))
        faces = ans["primitive_ids"].numpy().astype(np.int64)
        closest = ans["points"].numpy().astype(np.float64) + self.origin
        return faces, np.linalg.norm(closest - points, axis=1)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray hits: distance along the ray (inf on a miss), triangle id, barycentric (u, v)."""
        rays = np.hstack([np.asarray(origins, dtype=np.float64) - self.origin, directions])
        ans = self.scene.cast_rays(_tensor(rays.astype(np.float32)))
        t = ans["t_hit"].numpy().astype(np.float64)
        ids = ans["primitive_ids"].numpy().astype(np.int64)
        uvs = ans["primitive_uvs"].numpy().astype(np.float64)
        return t, ids, uvs

    def interpolated_normals(self, ids: np.ndarray, uvs: np.ndarray) -> np.ndarray:
        """Vertex normals interpolated at barycentric hits (Open3D: p = (1-u-v)·a + u·b + v·c)."""
        tri = np.asarray(self.mesh.faces)[ids]
        n = self.vertex_normals
        u, v = uvs[:, :1], uvs[:, 1:2]
        out = (1 - u - v) * n[tri[:, 0]] + u * n[tri[:, 1]] + v * n[tri[:, 2]]
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class RadialErrors:
    """Per reference-vertex radial error (NaN where no test surface was found)."""

    signed_mm: np.ndarray
    angle_deg: np.ndarray


def radial_errors(
    points: np.ndarray, normals: np.ndarray, test: Surface, max_distance_mm: float
) -> RadialErrors:
    """Signed distance from each point along its (unit, outward) normal to ``test``.

    Two rays per point: forward from ``point - eps·n`` along ``+n`` and backward from
    ``point + eps·n`` along ``-n``; the nearer hit within ``max_distance_mm`` wins.
    Also returns the angle between ``normals`` and the test normal at the hit
    (unsigned: flipped test winding is not a shape error)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    eps = RAY_EPS_MM
    t_f, id_f, uv_f = test.cast(points - eps * n, n)
    t_b, id_b, uv_b = test.cast(points + eps * n, -n)
    d_f = t_f - eps
    d_b = -(t_b - eps)
    use_f = np.abs(d_f) <= np.abs(d_b)
    signed = np.where(use_f, d_f, d_b)
    ids = np.where(use_f, id_f, id_b)
    uvs = np.where(use_f[:, None], uv_f, uv_b)
    hit = np.isfinite(signed) & (np.abs(signed) <= max_distance_mm)
    signed = np.where(hit, signed, np.nan)
    angle = np.full(len(points), np.nan)
    if hit.any():
        tn = test.interpolated_normals(ids[hit], uvs[hit])
        cos = np.abs(np.sum(tn * n[hit], axis=1))
        angle[hit] = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return RadialErrors(signed, angle)


@dataclass(frozen=True)
class SurfaceMetrics:
    mre_mm: float
    rmse_mm: float
    iqr_mm: float
    hausdorff_mm: float
    mae_deg: float
    p05_mm: float
    p95_mm: float
    n_reference_points: int
    matched_fraction: float
    """Fraction of reference ROI vertices whose radial ray found the test surface."""
    hausdorff_ref_to_test_mm: float
    hausdorff_test_to_ref_mm: float

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _boundary_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """Mask of faces with an edge on an open boundary."""
    groups = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    mask = np.zeros(len(mesh.faces), dtype=bool)
    if len(groups):
        mask[mesh.edges_face[groups]] = True
    return mask


def signed_distances_to(points: np.ndarray, surface: Surface) -> tuple[np.ndarray, np.ndarray]:
    """Closest-point distance from each point to ``surface``, signed by the surface's
    face normal (positive = outside), and the closest face index."""
    ans = surface.scene.compute_closest_points(surface._local(points))
    closest = ans["points"].numpy().astype(np.float64) + surface.origin
    faces = ans["primitive_ids"].numpy().astype(np.int64)
    normals = np.asarray(surface.mesh.face_normals, dtype=np.float64)[faces]
    diff = np.asarray(points, dtype=np.float64) - closest
    dist = np.linalg.norm(diff, axis=1)
    sign = np.where(np.sum(diff * normals, axis=1) < 0, -1.0, 1.0)
    return sign * dist, faces


@dataclass(frozen=True)
class SurfaceComparison:
    metrics: SurfaceMetrics
    ref_radial_mm: np.ndarray
    """Per reference vertex: signed radial error (NaN outside the ROI or unmatched)."""
    test_signed_mm: np.ndarray
    """Per test vertex: signed closest-point distance to the reference (NaN outside the ROI)."""


def surface_metrics(
    test: trimesh.Trimesh,
    ref: trimesh.Trimesh,
    ref_vertex_mask: np.ndarray | None = None,
    test_vertex_mask: np.ndarray | None = None,
    max_distance_mm: float = 10.0,
) -> SurfaceComparison:
    """Accuracy metrics of ``test`` (already aligned) against ``ref`` inside the ROI,
    given as masks of reference and test vertices (all vertices when None).

    Test vertices whose closest reference face lies on an open boundary of the
    reference (surface the reference does not have) are left out of the Hausdorff
    distance."""
    origin = ref.bounds.mean(axis=0)
    mask = np.ones(len(ref.vertices), dtype=bool) if ref_vertex_mask is None else np.asarray(ref_vertex_mask)
    tmask = (
        np.ones(len(test.vertices), dtype=bool) if test_vertex_mask is None else np.asarray(test_vertex_mask)
    )
    if not mask.any():
        raise ValueError("the ROI contains no reference vertex")
    pts = np.asarray(ref.vertices, dtype=np.float64)[mask]
    nrm = np.asarray(ref.vertex_normals, dtype=np.float64)[mask]
    test_surface = Surface(test, origin)
    ref_surface = Surface(ref, origin)
    rad = radial_errors(pts, nrm, test_surface, max_distance_mm)
    ok = np.isfinite(rad.signed_mm)
    if not ok.any():
        raise ValueError(f"no reference vertex found the test surface within {max_distance_mm} mm")
    d = rad.signed_mm[ok]
    # Hausdorff, both ways.
    h_rt = float(test_surface.distance(pts).max())
    tverts = np.asarray(test.vertices, dtype=np.float64)
    test_signed = np.full(len(tverts), np.nan)
    if tmask.any():
        sd, faces = signed_distances_to(tverts[tmask], ref_surface)
        keep = ~_boundary_faces(ref)[faces]
        sd = np.where(keep, sd, np.nan)
        test_signed[np.flatnonzero(tmask)] = sd
    h_tr = float(np.nanmax(np.abs(test_signed))) if np.isfinite(test_signed).any() else 0.0
    q25, q75 = np.percentile(d, [25, 75])
    p05, p95 = np.percentile(d, [5, 95])
    metrics = SurfaceMetrics(
        mre_mm=float(d.mean()),
        rmse_mm=float(np.sqrt(np.mean(d * d))),
        iqr_mm=float(q75 - q25),
        hausdorff_mm=max(h_rt, h_tr),
        mae_deg=float(np.nanmean(rad.angle_deg)),
        p05_mm=float(p05),
        p95_mm=float(p95),
        n_reference_points=int(mask.sum()),
        matched_fraction=float(ok.mean()),
        hausdorff_ref_to_test_mm=h_rt,
        hausdorff_test_to_ref_mm=h_tr,
    )
    full = np.full(len(ref.vertices), np.nan)
    full[np.flatnonzero(mask)] = rad.signed_mm
    return SurfaceComparison(metrics, full, test_signed)
