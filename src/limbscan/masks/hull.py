"""The masks of stage B cut to their common visual hull (:func:`hull_consistent`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from limbscan.config import MasksConfig
from limbscan.inputs import CameraIntrinsics
from limbscan.masks.prior import _project
from limbscan.records import MarkerPose


def hull_consistent(masks: Sequence[np.ndarray], poses: Sequence[tuple[np.ndarray, np.ndarray]],
                    K: np.ndarray, dist: np.ndarray, radius_mm: float, foot_radius_mm: float,
                    z_range_mm: tuple[float, float, float], voxel_mm: float, votes: int,
                    min_fraction: float = 0.0) -> list[np.ndarray]:
    """The masks cut to their common visual hull: what a mask holds must be inside the
    masks of the other views too.

    Voxels (``voxel_mm``, marker frame) fill the object's bound: a cylinder of
    ``radius_mm`` about the z axis from the marker plane up to ``z_range_mm[2]`` (the
    limb) and a slab of ``foot_radius_mm`` from ``z_range_mm[0]`` to ``z_range_mm[1]``
    (the base). A voxel is carved when at least ``votes`` views (``poses``:
    ``x_cam = R X + t``, mm), and at least ``min_fraction`` of the views that see it,
    see it outside their masks, grown by half a voxel (one wrong mask carves nothing);
    each mask is then cut to the splat of the voxels left, grown by half a voxel and
    2 px, so its outline stays its own. A patch of ground or
    background that a single view took for the base is not in the other views' masks
    and goes."""
    h, w = masks[0].shape
    v = float(voxel_mm)
    z_lo, z_hi, z_top = z_range_mm
    r = max(radius_mm, foot_radius_mm)
    g = np.arange(-r, r + 1e-9, v)
    zs = np.arange(z_lo, z_top + 1e-9, v)
    X, Y = np.meshgrid(g, g, indexing="ij")
    rr = np.hypot(X, Y).ravel()
    cols = []
    for z in zs:
        sel = ((rr <= radius_mm) & (0.0 <= z)) | ((rr <= foot_radius_mm) & (z_lo <= z <= z_hi))
        if np.any(sel):
            cols.append(np.column_stack([X.ravel()[sel], Y.ravel()[sel], np.full(sel.sum(), z)]))
    P = np.concatenate(cols)

    def pixels(R: np.ndarray, t: np.ndarray, pts: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pixel columns, rows, in-image flags and depths (mm) of ``pts``."""
        Xc = pts @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
        front = Xc[:, 2] > 1.0
        uv = np.full((len(pts), 2), -1, np.int64)
        if np.any(front):
            uv[front] = np.round(_project(Xc[front], K, dist)).astype(np.int64)
        ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        return uv[:, 0], uv[:, 1], ok, Xc[:, 2]

    def disc(radius_px: float) -> np.ndarray:
        k = 2 * int(np.ceil(radius_px)) + 1
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    half = 0.87 * float(K[0, 0]) * v  # half a voxel's diagonal, in px at 1 mm depth
    outside = np.zeros(len(P), np.int32)
    seen = np.zeros(len(P), np.int32)
    for m, (R, t) in zip(masks, poses, strict=True):
        u, vv, ok, z = pixels(R, t, P)
        if not np.any(ok):
            continue
        grown = cv2.dilate(m, disc(half / float(np.median(z[ok]))))
        hit = np.zeros(len(P), bool)
        hit[ok] = grown[vv[ok], u[ok]] > 0
        outside += ok & ~hit
        seen += ok
    kept = P[(outside < votes) | (outside < min_fraction * seen)]
    out = []
    for m, (R, t) in zip(masks, poses, strict=True):
        u, vv, ok, z = pixels(R, t, kept)
        if not np.any(ok):
            out.append(np.zeros_like(m))
            continue
        centres = np.zeros((h, w), np.uint8)
        centres[vv[ok], u[ok]] = 255
        # fill between the voxel centres (grown by the near voxels' size), half a voxel
        # more and 2 px
        splat = cv2.dilate(centres, disc(1.5 * half / float(np.percentile(z[ok], 2)) + 2.0))
        out.append(cv2.bitwise_and(m, splat))
    return out


def cut_to_hull(masks: list[np.ndarray], records: list[dict[str, Any]],
                poses: dict[str, MarkerPose], corners: list[np.ndarray],
                cam: CameraIntrinsics | None, cfg: MasksConfig) -> dict[str, Any]:
    """Cut the masks of the frames stage C posed to their common visual hull (in place);
    a summary for the report."""
    idx = [i for i, r in enumerate(records) if r["prior"] == "map"]
    if cfg.hull_votes <= 0 or cam is None or len(idx) <= cfg.hull_votes:
        return {"frames": 0}
    C = np.concatenate(corners)
    r_max = float(np.max(np.hypot(C[:, 0], C[:, 1])))
    cut = hull_consistent([masks[i] for i in idx],
                          [(poses[records[i]["frame"]].R, poses[records[i]["frame"]].t)
                           for i in idx], cam.K, cam.dist, r_max,
                          (1.0 + cfg.footprint_margin) * r_max,
                          (-(cfg.base_thickness_mm + 10.0), 10.0, cfg.max_height_mm),
                          cfg.hull_voxel_mm, cfg.hull_votes, cfg.hull_min_fraction)
    removed = []
    for i, m in zip(idx, cut, strict=True):
        before = max(int(np.count_nonzero(masks[i])), 1)
        removed.append(1.0 - int(np.count_nonzero(m)) / before)
        records[i]["hull_removed_fraction"] = round(removed[-1], 5)
        masks[i] = m
    return {"frames": len(idx), "voxel_mm": cfg.hull_voxel_mm, "votes": cfg.hull_votes,
            "min_fraction": cfg.hull_min_fraction,
            "removed_fraction_mean": round(float(np.mean(removed)), 5),
            "removed_fraction_max": round(float(np.max(removed)), 5)}
