"""Multi-view keypoint refinement of a sparse model's tracks (stage D).

SIFT places a keypoint at the centre of a difference-of-Gaussians blob. On a curved
surface seen from two directions the blob is foreshortened differently in each view,
so the two keypoints of one track do not mark quite the same surface point; their rays
cross inside a convex surface. On the ci synthetic scans the triangulated limb points
lie 0.08-0.12 mm inside the true surface (median), with ground-truth poses as much as
with the model's, and 0.2-0.26 mm from it (median distance).

Here every track is re-measured against one reference observation, the view that sees
the point most squarely: the surface around the point is taken as the plane through it
with the normal of its neighbouring points, each other view is resampled through the
plane's homography into the reference view's pixel grid, and OpenCV's ECC alignment
(``cv2.findTransformECC``, translation, zero-mean normalised so gain and offset do not
matter) finds where the reference patch lies in it. The refined observation is the
plane's image of that position. The reference keypoint itself is kept: all views then
mark the surface point the reference sees. Points are re-triangulated afterwards by a
bundle adjustment with the poses held (:func:`triangulate_with_fixed_poses`).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap


@dataclass(frozen=True)
class RefineParams:
    half_mm: float = 2.5
    """Half size of the aligned patch on the surface (mm; in pixels of the reference view
    at the point's depth, 3-12 px). Larger patches are less noisy but meet the surface's
    curvature (a plane is assumed). ci tt-cylindrical (0.42 mm/px), half sizes 4 / 6 / 8 px:
    limb points 0.205 / 0.170 / 0.178 mm from the surface (median; unrefined 0.256); the
    sfm test scene (0.7 mm/px), 3 / 4 / 6 px: 0.062 / 0.078 / 0.151 (unrefined 0.081)."""
    min_half_px: int = 3
    max_half_px: int = 12
    max_shift_px: float = 3.0
    """Observations the alignment moves farther than this are left where SIFT put them."""
    min_correlation: float = 0.7
    """ECC correlation below which an alignment is not trusted."""
    min_contrast: float = 2.0
    """Reference patches with a grey-level standard deviation under this are skipped."""
    normal_radius_mm: float = 12.0
    """Neighbourhood of the points whose plane gives a point's normal."""


def _image_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"cannot read {path}")
    return img.astype(np.float32)


def point_normals(xyz: np.ndarray, radius_mm: float, max_nn: int = 20) -> np.ndarray:
    """Unit normals (unoriented) of the points ``xyz`` (N x 3) from their neighbours'
    plane (Open3D)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=max_nn))
    return np.asarray(cloud.normals)


def refine_keypoints(rec: pycolmap.Reconstruction, images_dir: Path, params: RefineParams,
                     threads: int = 1) -> dict[str, Any]:
    """Refine, in place, the keypoints of every track of ``rec`` (COLMAP pixel
    convention, the images of ``images_dir`` named as in ``rec``). The 3D points are not
    moved: re-triangulate afterwards. Returns counts and the median shift (px)."""
    cam_ids = {rec.image(i).camera_id for i in rec.reg_image_ids()}
    K = {c: rec.cameras[c].calibration_matrix() for c in cam_ids}
    images: dict[int, np.ndarray] = {}
    poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        images[image_id] = _image_grey(images_dir / image.name)
        pose = image.cam_from_world()
        poses[image_id] = (np.asarray(pose.rotation.matrix()), np.asarray(pose.translation))
    centres = {i: -R.T @ t for i, (R, t) in poses.items()}
    point_ids = [p for p, pt in rec.points3D.items() if pt.track.length() >= 2]
    if not point_ids:
        return {"points": 0, "observations": 0, "refined": 0, "median_shift_px": None}
    xyz = np.array([rec.points3D[p].xyz for p in point_ids])
    normals = point_normals(xyz, params.normal_radius_mm)
    margin = int(np.ceil(params.max_shift_px)) + 1
    grids: dict[int, np.ndarray] = {}
    valid: dict[int, np.ndarray] = {}  # ECC's input mask: every resampled pixel counts
    for h in range(params.min_half_px, params.max_half_px + 1):
        g = np.arange(-h - margin, h + margin + 1, dtype=np.float64)
        gx, gy = np.meshgrid(g, g)
        grids[h] = np.stack([gx, gy, np.ones_like(gx)], axis=-1)
        valid[h] = np.full(gx.shape, 255, np.uint8)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)

    # read the model here: the workers touch only numpy arrays and OpenCV
    tracks = [[(el.image_id, el.point2D_idx) for el in rec.points3D[p].track.elements
               if el.image_id in poses] for p in point_ids]
    keypoints = {(i, j): np.asarray(rec.image(i).points2D[j].xy, np.float64)
                 for track in tracks for i, j in track}
    camera_of = {i: rec.image(i).camera_id for i in poses}

    def one(k: int) -> list[tuple[int, int, np.ndarray, float]]:
        X, track = xyz[k], tracks[k]
        if len(track) < 2:
            return []
        rays = np.array([centres[i] - X for i, _ in track])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        n = normals[k] if rays.mean(axis=0) @ normals[k] >= 0 else -normals[k]
        r = int(np.argmax(rays @ n))
        ref_id, ref_idx = track[r]
        Rr, tr = poses[ref_id]
        Kr_inv = np.linalg.inv(K[camera_of[ref_id]])
        xr = keypoints[(ref_id, ref_idx)]
        nc, Xc = Rr @ n, Rr @ X + tr
        depth = float(nc @ Xc)  # plane n_c . Y = depth in the reference camera
        if abs(depth) < 1e-9 or Xc[2] <= 0:
            return []
        focal = float(np.sqrt(K[camera_of[ref_id]][0, 0] * K[camera_of[ref_id]][1, 1]))
        h = int(np.clip(round(params.half_mm * focal / Xc[2]), params.min_half_px,
                        params.max_half_px))
        grid = grids[h]
        template = cv2.getRectSubPix(images[ref_id], (2 * h + 1, 2 * h + 1),
                                     (float(xr[0] - 0.5), float(xr[1] - 0.5)))
        if float(template.std()) < params.min_contrast:
            return []
        out = []
        for j, (image_id, idx) in enumerate(track):
            if j == r:
                continue
            Rj, tj = poses[image_id]
            R_rel = Rj @ Rr.T
            t_rel = tj - R_rel @ tr
            H = K[camera_of[image_id]] @ (R_rel + np.outer(t_rel, nc) / depth) @ Kr_inv
            pts = (grid + np.array([xr[0], xr[1], 0.0])) @ H.T
            if np.any(pts[..., 2] <= 0):
                continue
            m = (pts[..., :2] / pts[..., 2:] - 0.5).astype(np.float32)
            patch = cv2.remap(images[image_id], m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
            start = np.array([[1, 0, margin], [0, 1, margin]], np.float32)
            try:
                cc, warp = cv2.findTransformECC(template, patch, start, cv2.MOTION_TRANSLATION,
                                                criteria, valid[h], 1)
            except cv2.error:
                continue  # no convergence: texture too weak or too different
            s = np.asarray(warp, np.float64)[:, 2] - margin
            if cc < params.min_correlation or np.max(np.abs(s)) > params.max_shift_px:
                continue
            q = H @ np.array([xr[0] + s[0], xr[1] + s[1], 1.0])
            out.append((image_id, idx, q[:2] / q[2], float(cc)))
        return out

    with ThreadPoolExecutor(max(1, threads)) as pool:
        results = list(pool.map(one, range(len(point_ids)), chunksize=64))
    shifts = []
    observations = sum(len(t) - 1 for t in tracks if len(t) >= 2)
    for found in results:
        for image_id, idx, q, _ in found:
            shifts.append(float(np.linalg.norm(q - keypoints[(image_id, idx)])))
            rec.image(image_id).points2D[idx].xy = q
    return {"points": len(point_ids), "observations": int(observations), "refined": len(shifts),
            "median_shift_px": round(float(np.median(shifts)), 4) if shifts else None}


def triangulate_with_fixed_poses(rec: pycolmap.Reconstruction, ba: pycolmap.BundleAdjustmentOptions,
                                 point_ids: Sequence[int] | None = None) -> bool:
    """Bundle-adjust the 3D points of ``rec`` (all, or ``point_ids``) with every pose and
    the intrinsics held; True when Ceres' solution is usable."""
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
        cfg.set_constant_rig_from_world_pose(rec.image(image_id).frame_id)
    for camera_id in rec.cameras:
        cfg.set_constant_cam_intrinsics(camera_id)
    for point_id in (rec.points3D if point_ids is None else point_ids):
        cfg.add_variable_point(point_id)
    summary = pycolmap.create_default_bundle_adjuster(ba, cfg, rec).solve()
    return bool(summary.is_solution_usable())
