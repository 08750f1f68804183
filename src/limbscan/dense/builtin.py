"""The built-in CPU dense backend: a pure function of posed, masked views.

``reconstruct(views, params)`` → :class:`DenseResult` (points, raw mesh, report).
Steps: silhouette hull and fusion band → reference views and stereo partners →
semi-global-matching depth maps with NCC sub-pixel refinement → multi-view
geometric consistency → truncated signed-distance fusion carved by the
silhouettes → marching cubes → largest connected piece.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from limbscan.dense.filter import consistency_filter
from limbscan.dense.fusion import (
    Box,
    Silhouettes,
    extract_mesh,
    hull_box,
    integrate,
    largest_component,
    make_band,
)
from limbscan.dense.stereo import DepthMap, StereoParams, compute_depth
from limbscan.dense.views import FloatArray, View, neighbours_by_angle, select_pairs, select_references
from limbscan.errors import StageError
from limbscan.logs import progress

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuiltinParams:
    """Settings of the built-in backend (filled from :class:`limbscan.config.DenseConfig`)."""

    max_image_size: int = 960
    num_views: int = 40
    pairs_per_view: int = 2
    carve_views: int = 60
    voxel_mm: float = 1.0
    trunc_voxels: float = 4.0
    band_in_mm: float = 12.0
    silhouette_margin_px: float = 1.0
    z_min_mm: float = -2.0
    search_radius_mm: float = 300.0
    search_height_mm: float = 600.0
    min_agree: int = 2
    consistency_abs_mm: float = 1.0
    consistency_rel: float = 0.004
    consistency_neighbours: int = 6
    stereo: StereoParams = field(default_factory=StereoParams)


@dataclass
class DenseResult:
    mesh: trimesh.Trimesh
    points: FloatArray
    colors: NDArray[np.uint8]
    depths: list[DepthMap]
    report: dict[str, Any]


def look_at_point(views: list[View]) -> FloatArray:
    """Least-squares point closest to all optical axes."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for v in views:
        d = v.axis / np.linalg.norm(v.axis)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ v.center
    return np.asarray(np.linalg.lstsq(A, b, rcond=None)[0], dtype=np.float64)


def _check_views(views: list[View]) -> None:
    if len(views) < 3:
        raise StageError("dense", f"only {len(views)} posed views (need at least 3)",
                         "check the sfm stage's registered images (04_sfm/report.json)")
    empty = [v.name for v in views if not v.mask.any()]
    if len(empty) == len(views):
        raise StageError("dense", "every object mask is empty",
                         "check the masks stage (02_masks/contact_sheet.jpg)")


def reconstruct(views: list[View], params: BuiltinParams | None = None) -> DenseResult:
    """Dense surface of the masked object seen by ``views`` (mm, the views' world frame)."""
    p = params or BuiltinParams()
    _check_views(views)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    views = [v.resized(p.max_image_size) for v in views]
    usable = [v for v in views if v.mask.any()]
    target0 = look_at_point(usable)
    carve_idx = select_references(usable, p.carve_views, target0)
    sil = Silhouettes.from_views([usable[i] for i in carve_idx], p.silhouette_margin_px)
    r = p.search_radius_mm
    search = Box(np.array([target0[0] - r, target0[1] - r, p.z_min_mm]),
                 np.array([target0[0] + r, target0[1] + r, p.z_min_mm + p.search_height_mm]))
    coarse = max(4.0, (2 * r) / 80.0)
    box0 = hull_box(sil, search, coarse, z_cut=p.z_min_mm + 5.0, pad=2 * coarse)
    if not np.all(box0.hi > box0.lo):
        raise StageError("dense", "the object masks do not intersect in 3-D (empty silhouette hull)",
                         "check that the masks cover the limb and the poses are in the marker frame")
    # Refine the box at a finer step inside the coarse one.
    fine = min(coarse, 2 * p.voxel_mm)
    box = hull_box(sil, box0, fine, z_cut=p.z_min_mm + 5.0, pad=fine + 3 * p.voxel_mm)
    box = Box(np.array([box.lo[0], box.lo[1], p.z_min_mm]), box.hi)
    band = make_band(sil, box, p.voxel_mm, p.band_in_mm)
    times["hull_s"] = time.perf_counter() - t0
    log.info("dense: box %s..%s mm, %d blocks, %d voxels", np.round(box.lo, 1), np.round(box.hi, 1),
             len(band.blocks), band.points.shape[1])

    # ---- depth maps
    t1 = time.perf_counter()
    target = 0.5 * (box.lo + box.hi)
    refs = select_references(usable, p.num_views, target)
    pairs = select_pairs(usable, refs, target, per_ref=p.pairs_per_view)
    if not pairs:
        raise StageError("dense", f"no stereo pairs among {len(usable)} views",
                         "the views need neighbours 6-30 degrees apart around the limb")
    sample = np.ascontiguousarray(band.points[:, :: max(1, band.points.shape[1] // 20000)])
    depths: list[DepthMap] = []
    for pair in progress(pairs, "depth maps"):
        ref = usable[pair.ref]
        _, _, z = ref.project(sample)
        z = z[z > 0]
        if len(z) == 0:
            continue
        dm = compute_depth(ref, usable[pair.src], (float(z.min()), float(z.max())), p.stereo)
        if dm is not None:
            depths.append(dm)
    times["depth_s"] = time.perf_counter() - t1
    raw_count = int(sum(int(d.valid.sum()) for d in depths))

    # ---- geometric consistency
    t2 = time.perf_counter()
    if depths:
        centres = np.array([d.center for d in depths])
        dirs = target[None, :] - centres
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        neigh = []
        for i in range(len(depths)):
            cos = dirs @ dirs[i]
            cos[i] = -2.0
            neigh.append([int(j) for j in np.argsort(-cos)[: p.consistency_neighbours]])
        depths, kept = consistency_filter(depths, neigh, p.min_agree, p.consistency_abs_mm,
                                          p.consistency_rel)
    else:
        kept = []
    times["filter_s"] = time.perf_counter() - t2

    # ---- fusion
    t3 = time.perf_counter()
    trunc = p.trunc_voxels * p.voxel_mm
    tsdf, weight = integrate(band, depths, trunc)
    hull_d = sil.distance(band.points, cutoff=trunc)
    box_d = box.distance(band.points)
    fused = np.where(weight > 0, tsdf, np.minimum(hull_d, trunc)).astype(np.float32)
    sdf = np.maximum(np.maximum(fused, hull_d), box_d)
    sdf[~np.isfinite(sdf)] = trunc
    # Exact zeros at voxel centres make degenerate marching-cubes triangles.
    sdf[np.abs(sdf) < 1e-4 * p.voxel_mm] = 1e-4 * p.voxel_mm
    times["fusion_s"] = time.perf_counter() - t3
    t4 = time.perf_counter()
    mesh = largest_component(extract_mesh(band, sdf))
    times["mesh_s"] = time.perf_counter() - t4
    if len(mesh.faces) == 0:
        raise StageError("dense", "fusion produced an empty surface",
                         "check the masks and the camera poses")

    # ---- fused points
    pts_list, col_list = [], []
    for dm in depths:
        pts, idx = dm.points()
        pts_list.append(pts.T.astype(np.float64))
        if dm.image is not None:
            col_list.append(dm.image.reshape(-1)[idx])
        else:
            col_list.append(np.full(len(idx), 200, np.uint8))
    points = np.concatenate(pts_list) if pts_list else np.zeros((0, 3))
    grey = np.concatenate(col_list) if col_list else np.zeros(0, np.uint8)
    colors = np.repeat(grey[:, None], 3, axis=1).astype(np.uint8)
    times["total_s"] = time.perf_counter() - t0
    report: dict[str, Any] = {
        "backend": "builtin",
        "views_in": len(views),
        "views_with_mask": len(usable),
        "carve_views": len(carve_idx),
        "reference_views": [usable[i].name for i in refs],
        "pairs": [[usable[q.ref].name, usable[q.src].name, round(q.angle_deg, 1)] for q in pairs],
        "depth_maps": len(depths),
        "depth_pixels_raw": raw_count,
        "depth_pixels_consistent": int(sum(kept)),
        "points": len(points),
        "box_mm": [box.lo.tolist(), box.hi.tolist()],
        "voxel_mm": p.voxel_mm,
        "band_voxels": int(band.points.shape[1]),
        "observed_voxel_fraction": float((weight > 0).mean()) if len(weight) else 0.0,
        "mesh_vertices": len(mesh.vertices),
        "mesh_faces": len(mesh.faces),
        "watertight": bool(mesh.is_watertight),
        "times_s": {k: round(v, 2) for k, v in times.items()},
    }
    return DenseResult(mesh, points, colors, depths, report)


__all__ = ["BuiltinParams", "DenseResult", "View", "neighbours_by_angle", "reconstruct"]
