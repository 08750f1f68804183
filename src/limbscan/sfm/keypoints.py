"""Multi-view keypoint refinement of a sparse model's tracks (stage D).

SIFT places a keypoint at the centre of a difference-of-Gaussians blob. On a curved
surface seen from two directions the blob is foreshortened differently in each view,
so the two keypoints of one track do not mark quite the same surface point; their rays
cross inside a convex surface. On the ci synthetic scans the triangulated limb points
lie 0.08-0.12 mm inside the true surface (median), with ground-truth poses as much as
with the model's, and 0.2-0.26 mm from it (median distance); refined, 0.07-0.17 mm.

Here every track is re-measured against one reference observation, the view that sees
the point most squarely. The surface around the point is a quadric fitted to its
neighbouring sparse points (tangent plane through the point, curvature from the
neighbours; a plane where they are few). The reference patch's pixels are cast onto
that surface and projected into each other view, which is resampled there, and OpenCV's
ECC alignment (``cv2.findTransformECC``, translation, zero-mean normalised so gain and
offset do not matter) finds where the reference patch lies in it. The refined
observation is the projection of the surface point under the aligned position. The
reference keypoint itself is kept: all views then mark the surface point the reference
sees. Points are re-triangulated afterwards by a bundle adjustment with the poses held
(:func:`limbscan.sfm.adjust.adjust_points`). A plane warp (the homography) was tried first:
on curved skin its patches' rims land off the surface in the other views, which biased
the alignment as SIFT was biased (sfm test scene: 0.081 mm unrefined, plane 0.151 at
6 px patches, quadric 0.041).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap


@dataclass(frozen=True)
class RefineParams:
    half_mm: float = 3.5
    """Half size of the aligned patch on the surface (mm; in pixels of the reference view
    at the point's depth, 3-12 px). Larger patches are less noisy but reach farther into
    the surface's curvature, which the fitted quadric follows only approximately. ci
    tt-cylindrical (0.42 mm/px), 2.5 / 3.5 / 4.5 mm: limb points 0.201 / 0.170 / 0.173 mm
    from the surface (median; unrefined 0.256); the sfm test scene (0.7 mm/px): 0.033 /
    0.041 / 0.061 (unrefined 0.081). With a plane instead of the quadric the test scene
    got worse at 4 px and more (0.151 at 6 px)."""
    min_half_px: int = 3
    max_half_px: int = 12
    max_shift_px: float = 3.0
    """Observations the alignment moves farther than this are left where SIFT put them."""
    min_correlation: float = 0.7
    """ECC correlation below which an alignment is not trusted."""
    min_contrast: float = 2.0
    """Reference patches with a grey-level standard deviation under this are skipped."""
    normal_radius_mm: float = 12.0
    """Neighbourhood of the points that give a point's normal and curvature."""


def _image_grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"cannot read {path}")
    return img.astype(np.float32)


@dataclass(frozen=True)
class LocalSurface:
    """The surface around a point ``X``: height ``w = c0 a^2 + c1 a b + c2 b^2`` above
    its tangent plane (normal ``n``, axes ``u``, ``v``)."""

    X: np.ndarray
    n: np.ndarray
    u: np.ndarray
    v: np.ndarray
    c: np.ndarray

    def intersect(self, origin: np.ndarray, dirs: np.ndarray, iterations: int = 4) -> np.ndarray:
        """Where the rays ``origin + l * dirs`` (dirs: ... x 3) meet the surface (... x 3):
        from the tangent plane, a few fixed-point steps along each ray (the height is
        small against the ray's slope over the patch)."""
        dn = dirs @ self.n
        dn = np.where(np.abs(dn) < 1e-9, 1e-9, dn)
        lam = ((self.X - origin) @ self.n) / dn
        for _ in range(iterations if np.any(self.c) else 0):
            d = origin + lam[..., None] * dirs - self.X
            a, b, w = d @ self.u, d @ self.v, d @ self.n
            lam = lam + (self.c[0] * a * a + self.c[1] * a * b + self.c[2] * b * b - w) / dn
        return np.asarray(origin + lam[..., None] * dirs)


def local_surfaces(xyz: np.ndarray, radius_mm: float, min_neighbours: int = 12,
                   max_curvature_per_mm: float = 0.1) -> list[LocalSurface]:
    """For every point of ``xyz`` (N x 3): the surface of its neighbours within
    ``radius_mm``: the normal (unoriented) and tangent axes from their principal axes, and
    the quadric height coefficients fitted to them by least squares (with linear and
    constant terms, which are dropped: the tangent plane stays through the point); zeros,
    a plane, with fewer than ``min_neighbours``; curvature clipped to
    ``max_curvature_per_mm``). With fewer than 3 neighbours the axes are NaN."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    out = []
    for k, near in enumerate(tree.query_ball_point(xyz, radius_mm)):
        P = xyz[near] - xyz[k]
        if len(near) < 3:  # no neighbourhood: the caller faces the plane to the cameras
            out.append(LocalSurface(xyz[k], np.full(3, np.nan), np.full(3, np.nan),
                                    np.full(3, np.nan), np.zeros(3)))
            continue
        _, _, vt = np.linalg.svd(P - P.mean(axis=0), full_matrices=False)
        n, u, v = vt[2], vt[0], vt[1]
        c = np.zeros(3)
        if len(near) >= min_neighbours:
            a, b, w = P @ u, P @ v, P @ n
            A = np.column_stack([a * a, a * b, b * b, a, b, np.ones_like(a)])
            c = np.clip(np.linalg.lstsq(A, w, rcond=None)[0][:3], -0.5 * max_curvature_per_mm,
                        0.5 * max_curvature_per_mm)
        out.append(LocalSurface(xyz[k], n, u, v, c))
    return out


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
    surfaces = local_surfaces(xyz, params.normal_radius_mm)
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

    def project(image_id: int, P: np.ndarray) -> np.ndarray:
        R, t = poses[image_id]
        x = (P @ R.T + t) @ K[camera_of[image_id]].T
        return np.asarray(x[..., :2] / np.maximum(x[..., 2:], 1e-9))

    def one(k: int) -> list[tuple[int, int, np.ndarray]]:
        X, track = xyz[k], tracks[k]
        if len(track) < 2:
            return []
        rays = np.array([centres[i] - X for i, _ in track])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        surface = surfaces[k]
        if not np.all(np.isfinite(surface.n)):  # isolated point: a plane facing its views
            n = rays.mean(axis=0) / np.linalg.norm(rays.mean(axis=0))
            u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            surface = LocalSurface(X, n, u, np.cross(n, u), np.zeros(3))
        if rays.mean(axis=0) @ surface.n < 0:  # the normal toward the cameras
            surface = LocalSurface(X, -surface.n, surface.u, surface.v, -surface.c)
        n = surface.n
        r = int(np.argmax(rays @ n))
        ref_id, ref_idx = track[r]
        Rr, tr = poses[ref_id]
        Kr = K[camera_of[ref_id]]
        Xc = Rr @ X + tr
        if Xc[2] <= 0 or rays[r] @ n < 0.1:
            return []
        focal = float(np.sqrt(Kr[0, 0] * Kr[1, 1]))
        h = int(np.clip(round(params.half_mm * focal / Xc[2]), params.min_half_px,
                        params.max_half_px))
        xr = keypoints[(ref_id, ref_idx)]
        template = cv2.getRectSubPix(images[ref_id], (2 * h + 1, 2 * h + 1),
                                     (float(xr[0] - 0.5), float(xr[1] - 0.5)))
        if float(template.std()) < params.min_contrast:
            return []
        to_world = Rr.T @ np.linalg.inv(Kr)

        def surface_points(pix: np.ndarray) -> np.ndarray:
            return surface.intersect(centres[ref_id], pix @ to_world.T)

        P = surface_points(grids[h] + np.array([xr[0], xr[1], 0.0]))
        out = []
        for j, (image_id, idx) in enumerate(track):
            if j == r:
                continue
            m = (project(image_id, P) - 0.5).astype(np.float32)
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
            q = project(image_id, surface_points(np.array([xr[0] + s[0], xr[1] + s[1], 1.0])))
            out.append((image_id, idx, q))
        return out

    with ThreadPoolExecutor(max(1, threads)) as pool:
        results = list(pool.map(one, range(len(point_ids))))
    shifts = []
    observations = sum(len(t) - 1 for t in tracks if len(t) >= 2)
    for found in results:
        for image_id, idx, q in found:
            shifts.append(float(np.linalg.norm(q - keypoints[(image_id, idx)])))
            rec.image(image_id).points2D[idx].xy = q
    return {"points": len(point_ids), "observations": int(observations), "refined": len(shifts),
            "median_shift_px": round(float(np.median(shifts)), 4) if shifts else None}

