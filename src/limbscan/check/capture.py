"""What the check reads from a capture: per-frame figures over the whole capture and the
marker frames (a subsample) with the camera views posed from their markers."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np


@dataclass
class FrameSeries:
    """Per-frame figures of every decoded frame (or photo), in capture order."""

    index: np.ndarray
    """Source frame index (video) or photo number."""
    time_s: np.ndarray | None
    """Time in the video (None: photos)."""
    sharpness: np.ndarray
    """Stage A's score: variance of the Laplacian at ``frames.score_width``."""
    mean: np.ndarray
    """Mean grey level (0-255); NaN where not measured."""
    clipped: np.ndarray
    """Fraction of pixels at 250 or above; NaN where not measured."""
    names: list[str] = field(default_factory=list)
    """Photo names (photos only)."""


@dataclass
class MarkerFrame:
    """One frame of the subsample the markers are detected in."""

    index: int
    time_s: float | None
    name: str
    tags: dict[int, np.ndarray]
    """Corners per tag id (analysis pixels, undistorted, ArUco order)."""
    edges: Any = None
    """:class:`~limbscan.check.detect.EdgeStats` of its markers' outer edges (None: none)."""
    blur_px: float | None = None
    """Edge-blur sigma of its markers' outer edges (full-frame px; None: none measurable)."""
    cell_px: float | None = None
    """Median width of a marker cell (analysis px)."""
    side_px: float | None = None
    """Median marker side (full-frame px)."""


@dataclass
class View:
    """A marker frame's camera, seen from the base centre (marker frame)."""

    index: int
    time_s: float | None
    name: str
    n_tags: int
    posed: bool
    azimuth_deg: float = float("nan")
    """Counter-clockwise from marker 0's direction (the marker frame's x axis), seen from
    above."""
    elevation_deg: float = float("nan")
    """Above the base plane, from the base centre."""
    distance_mm: float = float("nan")
    """From the base centre."""
    blurred: bool = False
    """Its markers are too blurred for their size, or its frame is under the steady
    sharpness (set by the analysis)."""


@dataclass
class Capture:
    """Everything the analysis needs, from a scan folder or a work folder."""

    kind: Literal["video", "stills"]
    source: str
    fps: float
    size: tuple[int, int]
    """Full frame size (upright)."""
    analysis_size: tuple[int, int]
    fx_analysis: float
    """Focal length at the analysis size (px)."""
    series: FrameSeries
    marker_frames: list[MarkerFrame]
    views: list[View]
    tags_mapped: int = 0
    origin: str = "scan folder"
    """Where the figures come from: the scan folder (before the run) or the work folder."""
    decoded: str = "all frames"
    """Which frames of a video were decoded: "all frames" or "keyframes"."""
    length_s: float | None = None
    """The video's length (None: from the frames)."""

    @property
    def step_s(self) -> float:
        """Median time between two frames of the series (photos: 1)."""
        t = self.series.time_s
        if t is None or len(t) < 2:
            return 1.0 / self.fps if self.fps > 0 else 1.0
        return float(np.median(np.diff(t)))

    @property
    def duration_s(self) -> float:
        if self.length_s:
            return self.length_s
        t = self.series.time_s
        return float(t[-1] + self.step_s) if t is not None and len(t) else 0.0
