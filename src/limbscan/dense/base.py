"""Removing the marker base from the object masks by plane-induced parallax.

The object masks cover the limb *and* the marker base; seen from above, the
base's silhouette covers everything standing on it, so it cannot carve the
space around the limb. Points on the marker plane (z = 0) map between two views
by the plane's homography; a neighbour view warped by it therefore agrees with
the view on the base (no parallax) and disagrees on the limb (parallax grows with
the height above the plane). Mask pixels where most neighbours agree are base.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from limbscan.dense.views import FloatArray, View


def plane_homography(v: View, z: float = 0.0) -> FloatArray:
    """Homography from plane coordinates (x, y, 1) at height z to the view's pixels."""
    M = v.K @ np.hstack([v.R, v.t.reshape(3, 1)])
    H = np.stack([M[:, 0], M[:, 1], M[:, 2] * z + M[:, 3]], axis=1)
    return np.asarray(H, dtype=np.float64)


def _zncc(a: NDArray[np.float32], b: NDArray[np.float32], win: int
          ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    def box(x: NDArray[np.float32]) -> NDArray[np.float32]:
        out = np.asarray(cv2.blur(x, (win, win)), dtype=np.float32)
        return out

    ma, mb = box(a), box(b)
    va = np.maximum(box(a * a) - ma * ma, 0)
    vb = np.maximum(box(b * b) - mb * mb, 0)
    cov = box(a * b) - ma * mb
    ncc = cov / np.sqrt(np.maximum(va * vb, 1e-6))
    return ncc, np.sqrt(np.minimum(va, vb)), np.abs(ma - mb)


def limb_mask(view: View, neighbours: list[View], win: int = 7, ncc_min: float = 0.6,
              flat_std: float = 4.0, flat_diff: float = 10.0) -> NDArray[np.bool_]:
    """The view's mask without the pixels that lie on the marker plane."""
    grey = view.grey().astype(np.float32)
    w, h = view.size
    Ha = plane_homography(view)
    votes = np.zeros(grey.shape, np.int32)
    valid = np.zeros(grey.shape, np.int32)
    for nb in neighbours:
        H = plane_homography(nb) @ np.linalg.inv(Ha)  # view pixel -> neighbour pixel
        warped = np.asarray(cv2.warpPerspective(nb.grey().astype(np.float32), H, (w, h),
                                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                                borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0),
                            dtype=np.float32)
        inside = cv2.erode((warped >= 0).astype(np.uint8), np.ones((win, win), np.uint8)) > 0
        # Exposure differs between frames: compare after matching the means locally.
        ncc, std, diff = _zncc(grey, warped, win)
        agree = (ncc > ncc_min) | ((std < flat_std) & (diff < flat_diff))
        votes += agree & inside
        valid += inside
    plane = (valid > 0) & (votes * 2 >= np.maximum(valid, 1))
    limb = view.mask & ~plane
    limb_u8 = cv2.morphologyEx(limb.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(limb_u8, connectivity=8)
    if n <= 1:
        return np.zeros_like(view.mask)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = 1 + np.flatnonzero(areas >= max(0.1 * areas.max(), 50))
    limb = np.isin(labels, keep)
    # Fill holes (limb pixels that agreed with the plane by chance).
    filled = limb.astype(np.uint8).copy()
    ff = np.zeros((h + 2, w + 2), np.uint8)
    bg = (filled == 0).astype(np.uint8)
    cv2.floodFill(bg, ff, (0, 0), 2)
    filled[bg == 1] = 1
    return (filled > 0) & view.mask
