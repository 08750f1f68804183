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

from limbscan.config import DenseConfig
from limbscan.dense.base import limb_silhouette, main_cluster
from limbscan.dense.filter import consistency_filter
from limbscan.dense.fusion import (
    Box,
    Silhouettes,
    bounding_box,
    extract_mesh,
    hull_points,
    integrate,
    largest_component,
    make_band,
    spread,
)
from limbscan.dense.stereo import DepthMap, StereoParams, compute_depth
from limbscan.dense.views import (
    FloatArray,
    StereoPair,
    View,
    neighbours_by_angle,
    select_pairs,
    select_references,
)
from limbscan.errors import StageError
from limbscan.logs import progress

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuiltinParams:
    """Settings of the built-in backend (filled from :class:`limbscan.config.DenseConfig`)."""

    max_image_size: int = 960
    num_views: int = 40
    pairs_per_view: int = 2
    pair_angle_max_deg: float = 30.0
    carve_views: int = 60
    carve_votes: int = 2
    """Views that must put a point outside their mask to carve it (2: one wrong mask,
    e.g. a frame whose mask lost the limb, carves nothing)."""
    voxel_mm: float = 1.0
    trunc_voxels: float = 4.0
    free_space_weight: float = 0.3
    cos_power: float = 1.0
    """Fusion weight of a depth: ``cos(ray, normal) ** cos_power`` (0: all weigh 1)."""
    spread_voxels: int = 3
    """Radius (voxels) of the weighted filter of the fused distances (0: none). It smooths
    the depth noise and fills voxels that no depth map saw (free space above the base
    would otherwise stay inside the loose object hull and make bubbles)."""
    spread_fill_only: bool = False
    """The filter only fills voxels that no depth map observed (False: smooths all)."""
    spread_sigma: float = 1.2
    """Gaussian filter of this sigma (voxels, cut at ``spread_voxels``); 0: a box filter."""
    min_weight: float = 0.01
    """Voxels whose (filtered) weight is below this fraction of one full-weight depth are
    unseen: the silhouettes decide them."""
    band_in_mm: float = 12.0
    silhouette_margin_px: float = 1.0
    z_min_mm: float = -2.0
    limb_above_mm: float = 8.0
    roi_margin_mm: float = 25.0
    """With sparse points, depths are searched in the box of those above ``limb_above_mm``
    grown by this margin (the base is cut at ``z_min_mm``)."""
    roi_min_points: int = 50
    """Fewer sparse points above the base leave the depth search unbounded."""
    roi_max_gap_deg: float = 90.0
    """So does a wider gap in the points' azimuths around the limb (one side only)."""
    search_radius_mm: float = 300.0
    object_radius_mm: float = 200.0
    search_height_mm: float = 600.0
    min_agree: int = 2
    silhouette_support: int = 0
    consistency_abs_mm: float = 1.0
    consistency_rel: float = 0.004
    consistency_neighbours: int = 10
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


@dataclass
class DepthStage:
    """The views, silhouettes and raw depth maps: everything before the consistency filter."""

    views: list[View]
    usable: list[View]
    carve: list[View]
    sil_obj: Silhouettes
    box0: Box
    target0: FloatArray
    target: FloatArray
    refs: list[int]
    pairs: list[StereoPair]
    depths: list[DepthMap]
    times: dict[str, float]
    t0: float
    roi: Box | None = None
    """The limb's box from the sparse points that bounded the depth search (None: unbounded)."""


def consistency_neighbours(depths: list[DepthMap], target: FloatArray, k: int) -> list[list[int]]:
    """Per depth map, the ``k`` maps whose cameras look at ``target`` from the nearest
    directions; never the map of the same two images matched the other way round, whose
    errors are the same mismatch and would confirm each other."""
    centres = np.array([d.center for d in depths])
    dirs = target[None, :] - centres
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pairs = [frozenset((d.name, d.source)) for d in depths]
    neigh = []
    for i in range(len(depths)):
        order = [int(j) for j in np.argsort(-(dirs @ dirs[i])) if j != i and pairs[j] != pairs[i]]
        neigh.append(order[:k])
    return neigh


def reconstruct(views: list[View], params: BuiltinParams | None = None,
                sparse: FloatArray | None = None) -> DenseResult:
    """Dense surface of the masked object seen by ``views`` (mm, the views' world frame).
    ``sparse`` (3 x N, e.g. the SfM points) bounds the depth search to the limb's box."""
    p = params or BuiltinParams()
    return fuse_depths(compute_depths(views, p, sparse), p)


def limb_roi(sparse: FloatArray | None, p: BuiltinParams) -> Box | None:
    """The box that bounds the depth search: the sparse points above ``limb_above_mm``
    (those within 1.5x the 90th-percentile distance of their median axis; 0.5-99.5
    percentiles) grown by ``roi_margin_mm``, down to ``z_min_mm``. None (an unbounded
    search) with fewer than ``roi_min_points`` such points, or when they leave a gap wider
    than ``roi_max_gap_deg`` around the limb (points on one side only would cut the other
    side off)."""
    if sparse is None:
        return None
    pts = np.asarray(sparse, np.float64)
    pts = pts[:, np.isfinite(pts).all(axis=0) & (pts[2] > p.limb_above_mm)]
    if pts.shape[1] < p.roi_min_points:
        log.info("dense: %d SfM points above the base, too few to bound the depth search",
                 pts.shape[1])
        return None
    axis = np.median(pts[:2], axis=1)
    r = np.hypot(pts[0] - axis[0], pts[1] - axis[1])
    pts = pts[:, r <= 1.5 * np.percentile(r, 90)]  # mismatched points off the limb
    az = np.sort(np.degrees(np.arctan2(pts[1] - axis[1], pts[0] - axis[0])))
    gap = float(np.max(np.diff(np.concatenate([az, az[:1] + 360.0]))))
    if gap > p.roi_max_gap_deg:
        log.info("dense: the SfM points leave a %.0f deg gap around the limb; the depth "
                 "search is not bounded", gap)
        return None
    lo, hi = np.percentile(pts, [0.5, 99.5], axis=1)
    m = p.roi_margin_mm
    return Box(np.array([lo[0] - m, lo[1] - m, p.z_min_mm]), hi + m)


def _corners(box: Box) -> FloatArray:
    """The eight corners (3 x 8) of a box."""
    lo, hi = box.lo, box.hi
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], dtype=np.float64).T


def compute_depths(views: list[View], p: BuiltinParams, sparse: FloatArray | None = None
                   ) -> DepthStage:
    """Silhouette hull, reference views, stereo partners and their raw depth maps."""
    _check_views(views)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    views = [v.resized(p.max_image_size) for v in views]
    usable = [v for v in views if v.mask.any()]
    target0 = look_at_point(usable)
    carve_idx = select_references(usable, p.carve_views, target0)
    carve = [usable[i] for i in carve_idx]
    sil_obj = Silhouettes.from_views(carve, p.silhouette_margin_px, p.carve_votes)
    r = p.search_radius_mm
    search = Box(np.array([target0[0] - r, target0[1] - r, p.z_min_mm]),
                 np.array([target0[0] + r, target0[1] + r, p.z_min_mm + p.search_height_mm]))
    coarse = max(4.0, (2 * r) / 80.0)
    pts0 = hull_points(sil_obj, search, coarse)
    if pts0.shape[1] == 0:
        raise StageError("dense", "the object masks do not intersect in 3-D (empty silhouette hull)",
                         "check that the masks cover the limb and the poses are in the marker frame")
    # The object hull (limb + base) bounds the depth search.
    box0 = bounding_box(pts0, coarse, p.z_min_mm)
    pts1 = hull_points(sil_obj, box0, coarse / 2)
    hull_sample = pts1 if pts1.shape[1] else pts0
    roi = limb_roi(sparse, p)
    roi_pts = _corners(roi) if roi is not None else None
    times["hull_s"] = time.perf_counter() - t0

    # ---- depth maps
    t1 = time.perf_counter()
    target = 0.5 * (box0.lo + box0.hi)
    refs = select_references(usable, p.num_views, target)
    pairs = select_pairs(usable, refs, target, (6.0, p.pair_angle_max_deg),
                         per_ref=p.pairs_per_view)
    if not pairs:
        raise StageError("dense", f"no stereo pairs among {len(usable)} views",
                         f"the views need neighbours 6-{p.pair_angle_max_deg:g} degrees apart around "
                         "the limb")
    depths: list[DepthMap] = []
    for pair in progress(pairs, "depth maps"):
        ref = usable[pair.ref]
        u, v, z = ref.project(hull_sample)
        w, h = ref.size
        seen = (z > 0) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        if not seen.any():
            continue
        # The base's silhouette cone can reach the cameras: keep to the object's radius.
        zt = float(ref.project(target0.astype(np.float32).reshape(3, 1))[2][0])
        z_lo = max(float(z[seen].min()), zt - p.object_radius_mm, 0.2 * zt)
        z_hi = min(float(z[seen].max()), zt + p.object_radius_mm)
        if roi_pts is not None:
            zr = ref.project(roi_pts.astype(np.float32))[2]
            z_lo, z_hi = max(z_lo, float(zr.min())), min(z_hi, float(zr.max()))
        if z_hi <= z_lo:
            continue
        dm = compute_depth(ref, usable[pair.src], (z_lo, z_hi), p.stereo, roi_pts)
        if dm is not None:
            depths.append(dm)
    times["depth_s"] = time.perf_counter() - t1
    return DepthStage(views, usable, carve, sil_obj, box0, target0, target, refs, pairs, depths, times, t0,
                      roi)


def fuse_depths(st: DepthStage, p: BuiltinParams) -> DenseResult:
    """Consistency filter, limb silhouettes, fusion and marching cubes of a :class:`DepthStage`."""
    views, usable, carve, sil_obj = st.views, st.usable, st.carve, st.sil_obj
    target, refs, pairs, t0 = st.target, st.refs, st.pairs, st.t0
    depths, times = list(st.depths), dict(st.times)
    raw_count = int(sum(int(d.valid.sum()) for d in depths))

    # ---- geometric consistency
    t2 = time.perf_counter()
    if depths:
        neigh = consistency_neighbours(depths, target, p.consistency_neighbours)
        depths, kept = consistency_filter(depths, neigh, p.min_agree, p.consistency_abs_mm,
                                          p.consistency_rel)
    else:
        kept = []
    times["filter_s"] = time.perf_counter() - t2

    # ---- limb silhouettes (the object masks also cover the base) and the fusion band
    t3 = time.perf_counter()
    # Only well-confirmed depths shape the silhouettes (smeared depths must not protect themselves).
    cloud = [d.points(p.silhouette_support)[0] for d in depths]
    all_pts = np.concatenate(cloud, axis=1) if cloud else np.zeros((3, 0), np.float32)
    limb_pts = main_cluster(np.ascontiguousarray(all_pts[:, all_pts[2] > p.limb_above_mm]))
    if limb_pts.shape[1] < 100:
        raise StageError("dense", f"only {limb_pts.shape[1]} consistent depths above the base",
                         "check the masks (they must cover the limb) and the camera poses")
    # Silhouettes from the points plus their vertical shadow down to the split: where depths are
    # missing low on the limb this keeps the carving conservative (a limb stands on its base).
    sub = limb_pts[:, :: max(1, limb_pts.shape[1] // 60000)]
    z_split = p.limb_above_mm + 3.0
    shadow = [sub] + [np.stack([sub[0], sub[1], z_split + (sub[2] - z_split) * f]).astype(np.float32)
                      for f in (0.0, 0.25, 0.5, 0.75)]
    sil_pts = np.ascontiguousarray(np.concatenate([limb_pts, *shadow[1:]], axis=1))
    limb_masks = [limb_silhouette(v, sil_pts) for v in carve]
    sil = sil_obj.with_upper(limb_masks, z_split)
    lo_q = np.percentile(limb_pts, 0.2, axis=1)
    hi_q = np.percentile(limb_pts, 99.8, axis=1)
    pad = p.band_in_mm / 2 + 4 * p.voxel_mm
    box = Box(np.array([lo_q[0] - pad, lo_q[1] - pad, p.z_min_mm]),
              np.array([hi_q[0] + pad, hi_q[1] + pad, hi_q[2] + pad]))
    band = make_band(sil, box, p.voxel_mm, p.band_in_mm)
    times["band_s"] = time.perf_counter() - t3
    log.info("dense: box %s..%s mm, %d blocks, %d voxels", np.round(box.lo, 1), np.round(box.hi, 1),
             len(band.blocks), band.points.shape[1])

    # ---- fusion
    t4 = time.perf_counter()
    trunc = p.trunc_voxels * p.voxel_mm
    act = np.ascontiguousarray(band.points[:, band.active])
    tsdf, weight = integrate(act, depths, trunc, p.free_space_weight, p.cos_power)
    observed = float((weight > 0).mean()) if len(weight) else 0.0
    hull_d = sil.distance(act, cutoff=trunc)
    tsdf, weight = spread(act, p.voxel_mm, tsdf, weight, p.spread_voxels, p.spread_fill_only,
                          p.spread_sigma)
    # A voxel at the fringe of the depths' reach holds the filtered value of a few far
    # neighbours; below min_weight of one depth's weight it counts as unseen (a fringe
    # value of the wrong sign made a 10 mm pocket inside tt-conical's foot).
    unit = float((2 * p.spread_voxels + 1) ** 3) if p.spread_voxels > 0 and not p.spread_fill_only else 1.0
    seen = weight > p.min_weight * unit
    box_d = box.distance(act)
    fused = np.where(seen, tsdf, np.minimum(hull_d, trunc)).astype(np.float32)
    sdf_act = np.maximum(np.maximum(fused, hull_d), box_d)
    # Nothing is carved deeper than the band: keeps the surface closed inside the volume.
    deep = (hull_d < -p.band_in_mm) & (act[2] > sil.z_split)
    sdf_act[deep] = np.minimum(sdf_act[deep], -p.voxel_mm)
    sdf_act[~np.isfinite(sdf_act)] = trunc
    sdf = np.full(band.points.shape[1], -trunc, np.float32)
    sdf[band.active] = sdf_act
    # Exact zeros at voxel centres make degenerate marching-cubes triangles.
    sdf[np.abs(sdf) < 1e-4 * p.voxel_mm] = 1e-4 * p.voxel_mm
    times["fusion_s"] = time.perf_counter() - t4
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
        "carve_views": len(carve),
        "reference_views": [usable[i].name for i in refs],
        "pairs": [[usable[q.ref].name, usable[q.src].name, round(q.angle_deg, 1)] for q in pairs],
        "depth_maps": len(depths),
        "depth_pixels_raw": raw_count,
        "depth_pixels_consistent": int(sum(kept)),
        "points": len(points),
        "box_mm": [box.lo.tolist(), box.hi.tolist()],
        "search_box_mm": [st.roi.lo.tolist(), st.roi.hi.tolist()] if st.roi is not None else None,
        "voxel_mm": p.voxel_mm,
        "band_voxels": int(band.points.shape[1]),
        "band_voxels_active": int(band.active.sum()),
        "observed_voxel_fraction": observed,
        "mesh_vertices": len(mesh.vertices),
        "mesh_faces": len(mesh.faces),
        "watertight": bool(mesh.is_watertight),
        "times_s": {k: round(v, 2) for k, v in times.items()},
    }
    return DenseResult(mesh, points, colors, depths, report)


__all__ = ["BuiltinParams", "DenseResult", "View", "neighbours_by_angle", "reconstruct"]


def builtin_params(cfg: DenseConfig) -> BuiltinParams:
    """The built-in backend's parameters from the ``dense`` config section."""
    return BuiltinParams(max_image_size=cfg.max_image_size, num_views=cfg.num_views,
                         pairs_per_view=cfg.pairs_per_view,
                         pair_angle_max_deg=cfg.pair_angle_max_deg, carve_views=cfg.carve_views,
                         carve_votes=cfg.carve_votes,
                         voxel_mm=cfg.voxel_mm, band_in_mm=cfg.band_mm,
                         silhouette_margin_px=cfg.silhouette_margin_px, z_min_mm=cfg.z_min_mm)
