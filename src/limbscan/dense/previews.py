"""Depth-map previews for the dense stage's folder."""

from __future__ import annotations

import cv2
import numpy as np

from limbscan.dense.stereo import DepthMap


def depth_preview(dm: DepthMap) -> np.ndarray:
    """Colour-mapped depth (near = red), black where no depth."""
    d = dm.depth
    valid = d > 0
    out = np.zeros((*d.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        col = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_JET)
        out[valid] = col[valid]
    return out
