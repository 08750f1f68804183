"""Multi-view geometric consistency of depth maps."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from limbscan.dense.stereo import DepthMap
from limbscan.dense.views import F32


def pixel_index(u: F32, v: F32, w: int, h: int) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """Flat index of the nearest pixel (0 where outside) and the inside flags."""
    ui = np.rint(u)
    vi = np.rint(v)
    with np.errstate(invalid="ignore"):  # points at the camera centre project to NaN
        inside = (ui >= 0) & (vi >= 0) & (ui <= w - 1) & (vi <= h - 1)
        flat = np.where(inside, vi * w + ui, 0).astype(np.intp)
    return flat, inside


def sample_depth(dm: DepthMap, u: F32, v: F32) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Nearest-pixel depth of ``dm`` at pixel positions (0 where outside)."""
    w, h = dm.size
    flat, inside = pixel_index(u, v, w, h)
    out = np.where(inside, dm.depth.reshape(-1)[flat], np.float32(0.0))
    return out, inside


def consistency_filter(depths: list[DepthMap], neighbours: list[list[int]], min_agree: int,
                       abs_tol_mm: float, rel_tol: float) -> tuple[list[DepthMap], list[int]]:
    """Keep the depths that at least ``min_agree`` neighbouring depth maps confirm.

    A depth is confirmed by a neighbour when its 3-D point projects into the
    neighbour's valid depth with a depth difference below ``abs_tol_mm + rel_tol * z``.
    Returns the filtered depth maps and, per map, the number of depths kept.
    """
    out: list[DepthMap] = []
    kept: list[int] = []
    for i, dm in enumerate(depths):
        pts, idx = dm.points()
        agree = np.zeros(len(idx), np.int32)
        for j in neighbours[i]:
            other = depths[j]
            u, v, z = other.project(pts)
            d, inside = sample_depth(other, u, v)
            tol = abs_tol_mm + rel_tol * z
            agree += (inside & (d > 0) & (np.abs(d - z) < tol)).astype(np.int32)
        good = agree >= min_agree
        new = np.zeros_like(dm.depth)
        new.reshape(-1)[idx[good]] = dm.depth.reshape(-1)[idx[good]]
        support = np.zeros(dm.depth.shape, np.uint8)
        support.reshape(-1)[idx] = np.minimum(agree, 255).astype(np.uint8)
        out.append(DepthMap(dm.name, new, dm.K, dm.R, dm.t, dm.image, support, dm.cos, dm.source))
        kept.append(int(good.sum()))
    return out, kept
