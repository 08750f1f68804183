"""Two-stage rigid registration of a test mesh onto a reference (paper 2.2.4):
coarse alignment with FPFH features and RANSAC, then multi-scale point-to-plane ICP
(Open3D). The starting pose (identity) competes with the RANSAC pose, so meshes that
are already roughly in one frame (e.g. the marker frame) never get a worse start."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d
import trimesh

log = logging.getLogger(__name__)

MIN_FITNESS = 0.6
"""Below this overlap (the larger of the fraction of test points with a reference point
within the final correspondence distance and the converse fraction of reference
points, so that a test mesh longer or shorter than the reference still counts) the
alignment is reported as not converged."""


@dataclass(frozen=True)
class Registration:
    """Result of :func:`register`: ``transform`` maps test coordinates onto the reference."""

    transform: np.ndarray
    fitness: float
    """Fraction of (sampled) test points with a reference point within ``max_distance_mm``."""
    inlier_rmse_mm: float
    """RMS point-to-point distance of those inliers."""
    max_distance_mm: float
    """Correspondence distance of the finest ICP scale."""
    coarse: str
    """Which start won: "identity" or "ransac"."""
    coarse_fitness: float
    converged: bool
    warnings: list[str] = field(default_factory=list)
    reverse_fitness: float = 1.0
    """Fraction of (sampled) reference points with a test point within ``max_distance_mm``."""

    def to_json(self) -> dict[str, Any]:
        return {
            "transform": np.asarray(self.transform).tolist(),
            "fitness": self.fitness,
            "reverse_fitness": self.reverse_fitness,
            "inlier_rmse_mm": self.inlier_rmse_mm,
            "max_distance_mm": self.max_distance_mm,
            "coarse": self.coarse,
            "coarse_fitness": self.coarse_fitness,
            "converged": self.converged,
            "warnings": list(self.warnings),
        }


def identity_registration() -> Registration:
    """The registration used with ``--no-align``."""
    return Registration(np.eye(4), 1.0, 0.0, 0.0, "none", 1.0, True)


def _point_cloud(mesh: trimesh.Trimesh, max_points: int, seed: int) -> o3d.geometry.PointCloud:
    pts = np.array(mesh.vertices, dtype=np.float64)
    nrm = np.array(mesh.vertex_normals, dtype=np.float64)
    if len(pts) > max_points:
        idx = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        pts, nrm = pts[idx], nrm[idx]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    return pc


def _fpfh(pc: o3d.geometry.PointCloud, voxel: float) -> tuple[o3d.geometry.PointCloud, Any]:
    down = pc.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    )
    return down, feat


def _ransac(
    src: o3d.geometry.PointCloud, dst: o3d.geometry.PointCloud, voxel: float, seed: int
) -> np.ndarray:
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    s_down, s_feat = _fpfh(src, voxel)
    d_down, d_feat = _fpfh(dst, voxel)
    dist = 1.5 * voxel
    result = reg.registration_ransac_based_on_feature_matching(
        s_down,
        d_down,
        s_feat,
        d_feat,
        True,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    return np.asarray(result.transformation)


def _evaluate(
    src: o3d.geometry.PointCloud, dst: o3d.geometry.PointCloud, dist: float, transform: np.ndarray
) -> tuple[float, float]:
    ev = o3d.pipelines.registration.evaluate_registration(src, dst, dist, transform)
    return float(ev.fitness), float(ev.inlier_rmse)


def _overlap(
    src: o3d.geometry.PointCloud, dst: o3d.geometry.PointCloud, dist: float, transform: np.ndarray
) -> tuple[float, float, float, float]:
    """(larger of both fitnesses, test->ref fitness, test->ref inlier RMSE, ref->test fitness)."""
    fit, rmse = _evaluate(src, dst, dist, transform)
    rev, _ = _evaluate(dst, src, dist, np.linalg.inv(transform))
    return max(fit, rev), fit, rmse, rev


def _multi_scale_icp(
    src: o3d.geometry.PointCloud,
    dst: o3d.geometry.PointCloud,
    voxel: float,
    init: np.ndarray,
    scales: tuple[float, ...],
    distances: tuple[float, ...],
) -> np.ndarray:
    """Point-to-plane ICP from coarse to fine: at each scale both clouds are voxel
    down-sampled to ``voxel * scale`` and correspondences are searched within
    ``voxel * distance``."""
    reg = o3d.pipelines.registration
    transform = np.asarray(init, dtype=np.float64)
    for scale, dist in zip(scales, distances, strict=True):
        s = src.voxel_down_sample(voxel * scale)
        d = dst.voxel_down_sample(voxel * scale)
        d.normalize_normals()
        result = reg.registration_icp(
            s,
            d,
            voxel * dist,
            transform,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=50),
        )
        transform = np.asarray(result.transformation, dtype=np.float64)
    return transform


def register(
    test: trimesh.Trimesh,
    ref: trimesh.Trimesh,
    voxel_mm: float | None = None,
    max_points: int = 120_000,
    seed: int = 0,
    coarse: bool = True,
) -> Registration:
    """Rigidly align ``test`` onto ``ref``; returns the 4x4 transform and its quality.

    ``voxel_mm`` is the coarse voxel size (default: 1/50 of the reference's
    bounding-box diagonal); the coarse ICP runs at voxel and voxel/2 (correspondences
    within 3 and 1.5 voxels), the fine one at voxel/4 and voxel/20 (0.75 and 0.3
    voxel); fitness is evaluated at 0.75 voxel. ``coarse=False`` skips RANSAC (the
    meshes are already roughly aligned, e.g. repeats aligned to another repeat)."""
    diag = float(np.linalg.norm(ref.bounds[1] - ref.bounds[0]))
    voxel = float(voxel_mm) if voxel_mm else diag / 50.0
    src = _point_cloud(test, max_points, seed)
    dst = _point_cloud(ref, max_points, seed + 1)
    warnings: list[str] = []

    # Candidate starts: identity and FPFH + RANSAC. Each gets a coarse ICP; the better wins.
    starts: dict[str, np.ndarray] = {"identity": np.eye(4)}
    if coarse:
        try:
            starts["ransac"] = _ransac(src, dst, voxel, seed)
        except RuntimeError as exc:  # too few features on tiny inputs
            warnings.append(f"RANSAC coarse alignment failed ({exc}); using the identity start")
    coarse_dist = 2.0 * voxel
    best_name, best_t, best_fit = "identity", np.eye(4), (-1.0, 0.0)
    for name, start in starts.items():
        t = _multi_scale_icp(src, dst, voxel, start, (1.0, 0.5), (3.0, 1.5))
        fit, _, rmse, _ = _overlap(src, dst, coarse_dist, t)
        log.debug("coarse start %s: fitness %.3f rmse %.3f", name, fit, rmse)
        if (fit, -rmse) > best_fit:
            best_name, best_t, best_fit = name, t, (fit, -rmse)
    # Fine: (nearly) full-density point-to-plane ICP down to a correspondence distance of 0.3 voxel.
    fine = _multi_scale_icp(src, dst, voxel, best_t, (0.25, 0.05), (0.75, 0.3))
    final_dist = 0.75 * voxel
    overlap, fitness, rmse, reverse = _overlap(src, dst, final_dist, fine)
    converged = overlap >= MIN_FITNESS
    if not converged:
        warnings.append(
            f"alignment did not converge: ICP fitness {fitness:.2f} (reverse {reverse:.2f}) < {MIN_FITNESS}: "
            f"only {100 * overlap:.0f}% of the points lie within {final_dist:.2f} mm of the other mesh; "
            "the metrics below are not trustworthy -- check that both meshes show the same limb "
            "and crop the test mesh, or pre-align it and use --no-align"
        )
    log.info("registration: start %s, fitness %.3f, inlier RMSE %.3f mm", best_name, fitness, rmse)
    return Registration(fine, fitness, rmse, final_dist, best_name, best_fit[0], converged, warnings, reverse)
