"""Markers of the subsample: a quick detection (no sub-pixel edge fits: the check needs
poses to a degree, not corners to a hundredth of a pixel), the blur of the markers' outer
edges, and the cameras posed from a quick map of the flat base in the marker frame."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from limbscan.markers.detect import quad_problem
from limbscan.markers.dictionary import dictionary_size, get_dictionary
from limbscan.markers.geometry import undistort_points

from .capture import MarkerFrame, View
from .plane import marker_frame_2d, plane_layout, plane_pose

MAX_VIEW_RMS_PX = 3.0
"""A camera whose tags reproject worse than this (analysis px) in the marker map is a
misregistration and is not used: a false view inside a gap would hide it (the marker
stage's ``markers.max_frame_rms_px`` is 3 px on full frames; the check's quick corners
are within about 1 px)."""

class QuickDetector:
    """ArUco detection with the marker stage's sanity checks (expected ids, one per image,
    size, obliqueness, convexity), without its edge fits."""

    def __init__(self, dictionary: str, marker_ids: Sequence[int], min_side_px: float) -> None:
        self.dictionary = get_dictionary(dictionary)
        n = dictionary_size(self.dictionary)
        self.expected = set(marker_ids) if marker_ids else set(range(n))
        self.cells = int(self.dictionary.markerSize) + 2
        self.min_side_px = min_side_px
        params = cv2.aruco.DetectorParameters()
        params.perspectiveRemoveIgnoredMarginPerCell = 0.3  # as the marker stage: blurred bits
        # two thresholding windows (3 and 13 px) instead of three: detection twice as fast,
        # 2 % fewer markers found on the ci renders
        params.adaptiveThreshWinSizeMax = 13
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    def detect(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return {}
        found: dict[int, list[np.ndarray]] = {}
        for c, i in zip(corners, ids.ravel(), strict=True):
            found.setdefault(int(i), []).append(np.asarray(c, np.float64).reshape(4, 2))
        return {i: q[0] for i, q in sorted(found.items())
                if i in self.expected and len(q) == 1
                and not quad_problem(q[0], self.min_side_px, 0.2)}


PROFILE_STEP_PX = 0.25
"""Spacing of the samples of an edge profile, which runs from one cell inside the marker's
outline (the black border) to 1.5 cells outside (the white margin and the base beyond)."""

MAX_TAGS_MEASURED = 12
"""The largest tags of a frame whose edges are measured."""


@dataclass
class EdgeStats:
    """The outer edges of a frame's markers, per measured side (medians of its profiles)."""

    bright: np.ndarray
    """Grey level outside the edge (the white margin)."""
    dark: np.ndarray
    """Darkest grey level inside (the black border)."""
    slope: np.ndarray
    """Steepest rise across the edge (grey levels per px)."""


def edge_stats(gray: np.ndarray, quads: Sequence[np.ndarray], cells: int
               ) -> tuple[EdgeStats | None, float | None]:
    """The outer edges of the :data:`MAX_TAGS_MEASURED` largest markers (five profiles across
    the middle 40 % of each side) and the markers' median cell width (px)."""
    if not quads:
        return None, None
    q = np.asarray(quads, np.float64)                               # (tags, 4, 2)
    nxt = np.roll(q, -1, axis=1)
    lengths = np.linalg.norm(nxt - q, axis=2)                       # (tags, 4)
    cell_px = float(np.median(lengths)) / cells
    keep = np.argsort(-lengths.mean(axis=1))[:MAX_TAGS_MEASURED]
    a, b, length = q[keep].reshape(-1, 2), nxt[keep].reshape(-1, 2), lengths[keep].ravel()
    centres = np.repeat(q[keep].mean(axis=1), 4, axis=0)
    cell = length / cells
    use = cell >= 2.0
    if not use.any():
        return None, cell_px
    a, b, length, centres, cell = a[use], b[use], length[use], centres[use], cell[use]
    d = (b - a) / length[:, None]
    normal = np.c_[d[:, 1], -d[:, 0]]
    flip = np.einsum("ij,ij->i", 0.5 * (a + b) - centres, normal) < 0
    normal[flip] *= -1.0                                            # outward, to the margin
    along = np.linspace(0.3, 0.7, 5)
    samples = int(np.clip(np.ceil(2.5 * np.median(cell) / PROFILE_STEP_PX), 21, 161))
    across = np.linspace(-1.0, 1.5, samples)                        # in cells
    pts = (a[:, None, None, :] + (along[None, :, None, None] * length[:, None, None, None])
           * d[:, None, None, :]
           + (across[None, None, :, None] * cell[:, None, None, None]) * normal[:, None, None, :])
    flat = pts.reshape(-1, samples, 2).astype(np.float32)
    v = cv2.remap(gray.astype(np.float32), flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    step = np.repeat(cell, 5) * (across[1] - across[0])            # px between samples
    bright = np.median(v[:, across >= 0.6], axis=1)
    dark = v[:, across < 0].min(axis=1)
    grad = np.diff(v, axis=1) / step[:, None]
    mid = np.abs(0.5 * (across[1:] + across[:-1])) <= 0.6
    slope = grad[:, mid].max(axis=1)
    def per_side(x: np.ndarray) -> np.ndarray:
        return np.asarray(np.median(x.reshape(-1, 5), axis=1))
    return EdgeStats(per_side(bright), per_side(dark), per_side(slope)), cell_px


def ink_ratio(stats: Sequence[EdgeStats]) -> float:
    """The print's black relative to its white, from the sharpest edges of a capture (the
    10th percentile of dark / bright: blurred borders never reach the ink's black)."""
    if not stats:
        return 0.1
    ratios = np.concatenate([s.dark / np.maximum(s.bright, 1.0) for s in stats])
    return float(np.clip(np.percentile(ratios, 10), 0.0, 0.5)) if len(ratios) else 0.1


def edge_sigma(stats: EdgeStats, ink: float) -> float | None:
    """The blur (sigma, px) of a frame's marker edges: a Gaussian-blurred step from the ink's
    black (``ink`` x white) to white rises at most (white - black) / (sqrt(2 pi) sigma) per
    px, whatever the border's width; the frame's figure is the 75th percentile of its sides
    (motion blur widens only the sides across the motion). None: no side with contrast."""
    contrast = stats.bright * (1.0 - ink)
    ok = (contrast >= 20.0) & (stats.slope > 0)
    if not ok.any():
        return None
    sigma = contrast[ok] / (np.sqrt(2.0 * np.pi) * stats.slope[ok])
    return float(np.percentile(sigma, 75))


def full_frame_blur(sigma: float | None, scale: float) -> float | None:
    """An edge-blur sigma measured on a frame downscaled ``scale`` times (area filter), in
    full-frame px: the filter's own box (variance (1 - 1/scale^2) / 12 px^2) taken out."""
    if sigma is None:
        return None
    box = (1.0 - 1.0 / (scale * scale)) / 12.0 if scale > 1 else 0.0
    return scale * math.sqrt(max(sigma * sigma - box, 0.0))


def finish_blur(frames: Sequence[MarkerFrame], scale: float) -> None:
    """Every marker frame's ``blur_px`` (full-frame px) from its edges and the capture's ink
    ratio; ``scale``: full-frame px per analysis px."""
    ink = ink_ratio([f.edges for f in frames if f.edges is not None])
    for f in frames:
        if f.edges is not None:
            f.blur_px = full_frame_blur(edge_sigma(f.edges, ink), scale)


def undistort_tags(tags: dict[int, np.ndarray], K: np.ndarray, dist: np.ndarray | None
                   ) -> dict[int, np.ndarray]:
    if dist is None or not np.any(dist != 0):
        return tags
    return {i: undistort_points(q, K, dist) for i, q in tags.items()}


def pose_views(frames: Sequence[MarkerFrame], K: np.ndarray, size_mm: float
               ) -> tuple[list[View], int]:
    """Every marker frame's camera seen from the base centre, and the number of tags mapped.

    The tags are mapped in the base plane (:mod:`~limbscan.check.plane`) and expressed in
    the marker frame: the base plane is z = 0, the origin the centroid of the tags (the base
    centre), x points toward the lowest id. A frame seeing two mapped tags is posed from
    them; one tag alone is ambiguous (its mirror pose fits about as well)."""
    views = [View(f.index, f.time_s, f.name, len(f.tags), False) for f in frames]
    layout = plane_layout({f.name: f.tags for f in frames}, K, size_mm)
    if len(layout) < 2:
        return views, len(layout)
    layout = marker_frame_2d(layout)
    for f, v in zip(frames, views, strict=True):
        posed = plane_pose(layout, f.tags, K)
        if posed is None or posed[1] > MAX_VIEW_RMS_PX:
            continue
        T = posed[0]
        c = -T[:3, :3].T @ T[:3, 3]
        v.posed = True
        v.azimuth_deg = math.degrees(math.atan2(c[1], c[0])) % 360.0
        v.elevation_deg = math.degrees(math.atan2(c[2], math.hypot(c[0], c[1])))
        v.distance_mm = float(np.linalg.norm(c))
    return views, len(layout)
