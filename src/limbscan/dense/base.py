"""Limb silhouettes without the marker base.

The object masks cover the limb *and* the marker base. Seen from above, the
base's silhouette covers everything standing on it, so it cannot carve the space
around the limb. The limb's own silhouette in every carving view is therefore
rebuilt from the reconstructed limb points (consistent depths above the marker
plane): projected, grown, closed, hole-filled and kept inside the object mask.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from limbscan.dense.filter import pixel_index
from limbscan.dense.views import F32, View


def fill_holes(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The mask with every background region not connected to the image border filled."""
    h, w = mask.shape
    bg = np.ones((h + 2, w + 2), np.uint8)
    bg[1:-1, 1:-1] = (~mask).astype(np.uint8)
    ff = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(bg, ff, (0, 0), 2)
    return np.asarray(mask | (bg[1:-1, 1:-1] == 1))


def limb_silhouette(view: View, limb_points: F32, grow_px: int = 2, close_px: int = 9
                    ) -> NDArray[np.bool_]:
    """The view's limb silhouette from reconstructed limb points (3 x N), inside its object mask."""
    w, h = view.size
    u, v, z = view.project(limb_points)
    flat, inside = pixel_index(u, v, w, h)
    hit = np.zeros(h * w, np.uint8)
    hit[flat[inside & (z > 0)]] = 1
    m = np.asarray(hit.reshape(h, w), dtype=np.uint8)
    if grow_px > 0:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
        m = np.asarray(cv2.dilate(m, disc), dtype=np.uint8)
    if close_px > 0:
        m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (close_px, close_px))), dtype=np.uint8)
    return fill_holes(m > 0) & view.mask


def main_cluster(points: F32, cell_mm: float = 2.0, min_count: int = 3) -> F32:
    """The points (3 x N) of the largest 26-connected cluster of dense ``cell_mm`` cells.

    Drops sparse outliers and detached noise (e.g. on the base) before the limb
    points define the silhouettes and the fusion box.
    """
    from scipy import ndimage

    if points.shape[1] == 0:
        return points
    lo = points.min(axis=1)
    cell = np.floor((points - lo[:, None]) / cell_mm).astype(np.int64)
    dims = cell.max(axis=1) + 1
    flat = np.ravel_multi_index((cell[0], cell[1], cell[2]), tuple(int(d) for d in dims))
    counts = np.bincount(flat, minlength=int(np.prod(dims)))
    occupied = (counts >= min_count).reshape(tuple(int(d) for d in dims))
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return points[:, :0]
    sizes = np.bincount(labels.ravel())[1:]
    best = 1 + int(np.argmax(sizes))
    keep = labels.ravel()[flat] == best
    return np.ascontiguousarray(points[:, keep])
