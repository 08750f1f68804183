"""ArUco detection with sub-pixel corner refinement and sanity checks."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from limbscan import srgb
from limbscan.errors import ConfigError
from limbscan.markers.dictionary import dictionary_size, get_dictionary
from limbscan.markers.geometry import FrameObservations
from limbscan.markers.refine import refine_corners, remove_dilation


@dataclass
class DetectionResult:
    """Markers found in one image (corners undistorted when a distortion model is given)."""

    tags: FrameObservations = field(default_factory=dict)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    sigma: dict[int, float] = field(default_factory=dict)
    """Standard error (px) of each tag's corners, from its edge fits."""
    dilation_px: float | None = None
    """Outward shift of the black outlines removed from the corners (None: not estimated)."""


class MarkerDetector:
    """ArUco detection with sub-pixel corner refinement and sanity checks.

    A detection is rejected when its id is not among ``expected_ids`` (when given),
    when the same id appears twice in one image, or when its quad is degenerate (not
    convex, a side shorter than ``min_side_px``, a side ratio under ``min_side_ratio``, cells
    thinner than ``min_cell_px``) or its edges are not straight (occluded, damaged).
    """

    def __init__(self, dictionary: str, expected_ids: Iterable[int] | None = None,
                 min_side_px: float = 8.0, min_side_ratio: float = 0.2, min_cell_px: float = 2.0,
                 correct_dilation: bool = False, tone: str = "linear",
                 inner_edge: str = "level", dilation_per_tag: bool = False,
                 common_level: bool = False) -> None:
        self.dictionary_name = dictionary
        self.dictionary = get_dictionary(dictionary)
        n = dictionary_size(self.dictionary)
        ids = set(int(i) for i in expected_ids) if expected_ids else set(range(n))
        bad = sorted(i for i in ids if not 0 <= i < n)
        if bad:
            raise ConfigError(f"marker ids {bad} do not exist in {dictionary} (ids 0..{n - 1})",
                              "fix markers.marker_ids or the dictionary in scan.yaml")
        self.expected_ids = ids
        self.min_side_px = min_side_px
        self.min_side_ratio = min_side_ratio
        self.min_cell_px = min_cell_px
        self.correct_dilation = correct_dilation
        self.dilation_per_tag = dilation_per_tag
        self.common_level = common_level
        if inner_edge not in ("level", "centroid"):
            raise ConfigError(f"unknown inner-edge method {inner_edge!r}", "use 'level' or 'centroid'")
        self.inner_edge = inner_edge
        if tone not in ("linear", "srgb"):
            raise ConfigError(f"unknown image tone {tone!r}", "use 'linear' or 'srgb'")
        self.tone = tone
        self._cell_cache: dict[int, np.ndarray] = {}
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMaxIterations = 60
        params.cornerRefinementMinAccuracy = 0.005
        # read each bit from the middle 40 % of its cell (OpenCV: 74 %): blurred bits
        # bleed into their neighbours' edges (markers of 9-16 px cells under a 2-3 px
        # blur: 5/15 -> 13/15 found)
        params.perspectiveRemoveIgnoredMarginPerCell = 0.3
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    def _cells(self, tag_id: int) -> np.ndarray:
        if tag_id not in self._cell_cache:
            n = self.dictionary.markerSize + 2
            img = cv2.aruco.generateImageMarker(self.dictionary, tag_id, n, borderBits=1)
            self._cell_cache[tag_id] = np.asarray(img < 128)
        return self._cell_cache[tag_id]

    def detect(self, image: np.ndarray, K: np.ndarray | None = None,
               dist: np.ndarray | None = None) -> DetectionResult:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        out = DetectionResult()
        if ids is None:
            return out
        found: dict[int, list[np.ndarray]] = {}
        deltas: dict[int, float] = {}
        edges = 255.0 * srgb.to_linear(gray) if self.tone == "srgb" else gray
        for c, i in zip(corners, ids.ravel(), strict=True):
            found.setdefault(int(i), []).append(np.asarray(c, np.float64).reshape(4, 2))
        for tag_id, quads in sorted(found.items()):
            if tag_id not in self.expected_ids:
                out.rejected.append({"id": tag_id, "reason": "id not expected on the base"})
                continue
            if len(quads) > 1:
                out.rejected.append({"id": tag_id, "reason": f"seen {len(quads)} times in one image"})
                continue
            reason = quad_problem(quads[0], self.min_side_px, self.min_side_ratio, self.min_cell_px,
                                  self.dictionary.markerSize + 2)
            if reason:
                out.rejected.append({"id": tag_id, "reason": reason})
                continue
            undistort = (K, dist) if K is not None and dist is not None and np.any(dist != 0) else None
            refined = refine_corners(edges, quads[0], self.dictionary.markerSize + 2, undistort=undistort,
                                     black=self._cells(tag_id) if self.correct_dilation else None,
                                     inner_edge=self.inner_edge, common_level=self.common_level)
            if refined is None:
                out.rejected.append({"id": tag_id, "reason": "edges not straight (occluded or damaged)"})
                continue
            q, sigma, delta = refined
            out.sigma[tag_id] = sigma
            out.tags[tag_id] = q
            if delta is not None:
                deltas[tag_id] = delta
        lens = (K, dist) if K is not None and dist is not None and np.any(dist != 0) else None
        if len(deltas) >= 2 and out.tags:
            # one shift per image: the tone curve and blur are the image's, the toner the print's
            out.dilation_px = float(np.median(list(deltas.values())))
            if self.dilation_per_tag:
                # ... or each measured tag its own (blur and defocus vary across the image);
                # the others get the image's median
                out.tags = {i: remove_dilation({i: q}, deltas.get(i, out.dilation_px), lens)[i]
                            for i, q in out.tags.items()}
            else:
                out.tags = remove_dilation(out.tags, out.dilation_px, lens)
        return out


def quad_problem(quad: np.ndarray, min_side_px: float, min_side_ratio: float,
                 min_cell_px: float = 0.0, cells: int = 6) -> str:
    """Why a detected quad is not a trustworthy marker ('' when it is).

    A marker of ``cells`` modules across whose cells are thinner than ``min_cell_px``
    in some direction (small, or seen too obliquely) cannot have its edges measured.
    """
    if not np.all(np.isfinite(quad)):
        return "non-finite corners"
    sides = np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)
    if sides.min() < min_side_px:
        return f"too small ({sides.min():.1f} px side)"
    if sides.min() < min_side_ratio * sides.max():
        return f"too oblique (side ratio {sides.min() / sides.max():.2f})"
    if not cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2)):
        return "not convex"
    if min_cell_px > 0:
        widths = []
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            d = (b - a) / np.linalg.norm(b - a)
            widths.append(float(np.max(np.abs((quad - a) @ np.array([d[1], -d[0]])))))
        if min(widths) / cells < min_cell_px:
            return f"cells too thin ({min(widths) / cells:.1f} px)"
    return ""
