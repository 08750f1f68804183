"""Posed views and the choice of reference views and their stereo partners.

A :class:`View` is one undistorted image with its object mask and pinhole camera
in the marker frame (millimetres): ``x_cam = R @ X + t``, OpenCV axes, ``K`` in
OpenCV pixel convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
F32 = NDArray[np.float32]


def project(K: FloatArray, R: FloatArray, t: FloatArray, pts: F32) -> tuple[F32, F32, F32]:
    """Pixel coordinates u, v and depth z of world points given as a 3 x N float32 array.

    (A 3x4 @ 3xN float32 product: ~50x faster than ``N x 3 @ 3 x 3`` float64 here.)
    """
    M = (K @ np.hstack([R, t.reshape(3, 1)])).astype(np.float32)
    q = M[:, :3] @ pts + M[:, 3:]
    z = q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.float32(1.0) / z
    return q[0] * inv, q[1] * inv, z


@dataclass
class View:
    """One posed, undistorted image with its object mask."""

    name: str
    image: NDArray[np.uint8]
    """H x W x 3 (BGR) or H x W grey image."""
    mask: NDArray[np.bool_]
    """H x W, True on the object (limb + marker base)."""
    K: FloatArray
    R: FloatArray
    t: FloatArray
    meta: dict[str, object] = field(default_factory=dict)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.mask.shape[1]), int(self.mask.shape[0])

    @property
    def center(self) -> FloatArray:
        """Camera centre in the world frame."""
        return -self.R.T @ self.t

    @property
    def axis(self) -> FloatArray:
        """Viewing direction (optical axis) in the world frame."""
        return self.R[2].astype(np.float64)

    def grey(self) -> NDArray[np.uint8]:
        if self.image.ndim == 2:
            return self.image
        return np.asarray(cv2.cvtColor(self.image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)

    def project(self, pts: F32) -> tuple[F32, F32, F32]:
        """``u, v, z`` of world points given as 3 x N float32."""
        return project(self.K, self.R, self.t, pts)

    def resized(self, max_side: int) -> View:
        """This view scaled so that its longer side is at most ``max_side`` pixels."""
        w, h = self.size
        s = min(1.0, max_side / float(max(w, h)))
        if s >= 1.0:
            return self
        nw, nh = round(w * s), round(h * s)
        sx, sy = nw / w, nh / h
        image = np.asarray(cv2.resize(self.image, (nw, nh), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        mask = cv2.resize(self.mask.astype(np.uint8) * 255, (nw, nh), interpolation=cv2.INTER_AREA) >= 128
        K = self.K.copy()
        # Pixel centres at integer coordinates: x' = (x + 0.5) * s - 0.5.
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return View(self.name, image, mask, K, self.R, self.t, dict(self.meta))


@dataclass(frozen=True)
class StereoPair:
    """A reference view and the partner its depth map is matched against."""

    ref: int
    src: int
    angle_deg: float
    """Triangulation angle at the object centre."""


def select_references(views: list[View], n: int, target: FloatArray) -> list[int]:
    """``n`` reference views spread evenly over the viewing directions (farthest-point sampling)."""
    if n >= len(views):
        return list(range(len(views)))
    dirs = np.array([target - v.center for v in views], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # Start from the view that looks most downward (covers the distal end), then spread.
    chosen = [int(np.argmin(dirs[:, 2]))]
    best = dirs @ dirs[chosen[0]]
    for _ in range(n - 1):
        nxt = int(np.argmin(best))
        chosen.append(nxt)
        best = np.maximum(best, dirs @ dirs[nxt])
    return sorted(chosen)


def select_pairs(views: list[View], refs: list[int], target: FloatArray,
                 angle_range_deg: tuple[float, float] = (6.0, 30.0),
                 ideal_angle_deg: float = 15.0, per_ref: int = 1) -> list[StereoPair]:
    """For each reference, the partners with a good triangulation angle and a sideways baseline.

    Candidates need a triangulation angle (at ``target``) within ``angle_range_deg``;
    among those the score prefers angles near ``ideal_angle_deg``, baselines that lie
    along the reference image's x axis (cheap horizontal rectification), and similar
    distances to the object.
    """
    centers = np.array([v.center for v in views])
    rays = target[None, :] - centers
    dist = np.linalg.norm(rays, axis=1)
    rays /= dist[:, None]
    lo, hi = angle_range_deg
    pairs: list[StereoPair] = []
    for r in refs:
        cos = np.clip(rays @ rays[r], -1.0, 1.0)
        ang = np.degrees(np.arccos(cos))
        base = centers - centers[r]
        base_cam = base @ views[r].R.T
        horiz = np.abs(base_cam[:, 0]) / np.maximum(np.linalg.norm(base_cam[:, :2], axis=1), 1e-9)
        ratio = np.abs(np.log(dist / dist[r]))
        score = np.abs(ang - ideal_angle_deg) / ideal_angle_deg + 2.0 * (1.0 - horiz) + 3.0 * ratio
        ok = (ang >= lo) & (ang <= hi) & (horiz > 0.7)
        ok[r] = False
        cands = np.flatnonzero(ok)
        if len(cands) == 0:
            continue
        order = [int(c) for c in cands[np.argsort(score[cands])]]
        # the best partner, then the best on the other side of the reference (when there is
        # one), then the next best on either side
        side = np.sign(base_cam[order[0], 0])
        taken = [order[0], *[c for c in order[1:] if np.sign(base_cam[c, 0]) != side][:1]]
        taken += [c for c in order if c not in taken]
        for c in taken[:per_ref]:
            pairs.append(StereoPair(r, c, float(ang[c])))
    return pairs


def neighbours_by_angle(views: list[View], i: int, target: FloatArray, k: int) -> list[int]:
    """The ``k`` views whose viewing direction towards ``target`` is closest to view ``i``'s."""
    dirs = np.array([target - v.center for v in views], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    cos = dirs @ dirs[i]
    cos[i] = -2.0
    return [int(j) for j in np.argsort(-cos)[:k]]
