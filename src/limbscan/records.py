"""The contract records: what one stage hands to the next through the work folder.

:class:`~limbscan.scanfolder.ScanFolder` reads and writes them (its ``load_x`` /
``save_x`` pairs); the stages build them from their own results. All in the marker
frame, millimetres, OpenCV pixel convention (pixel centres at integers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MarkerPose:
    """A camera pose from the marker map: x_cam = R X_world + t (mm, marker frame)."""

    R: np.ndarray
    t: np.ndarray
    n_tags: int = 0
    """Tags the marker stage saw in this frame."""
    rms_px: float = 0.0
    """The frame's corner reprojection RMS in the marker map (px)."""
    edge_sigma_px: float = 0.0
    """Median standard error of the frame's fitted marker edges (px)."""

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(-self.R.T @ self.t)

    @property
    def axis(self) -> np.ndarray:
        """Viewing direction (the camera's +z) in the world frame."""
        return np.asarray(self.R[2])


@dataclass(frozen=True)
class TagPose:
    """One tag of the marker map: its 4 corners (ArUco order) and its pose (tag -> world)."""

    corners_mm: np.ndarray
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True)
class MarkerMapRecord:
    """``03_markers/map.json``: the printed marker side and every mapped tag."""

    size_mm: float
    tags: dict[int, TagPose]

    @property
    def corners(self) -> dict[int, np.ndarray]:
        """Tag id -> 4x3 corners (mm, marker frame, ArUco order)."""
        return {i: tag.corners_mm for i, tag in self.tags.items()}


@dataclass(frozen=True)
class TagObservation:
    """One tag's corners as a frame saw them (4x2 pinhole pixels of the frames' K, outline
    dilation removed) and their standard error (px)."""

    corners_px: np.ndarray
    sigma_px: float = 0.0


MarkerObservations = dict[str, dict[int, TagObservation]]
"""Frame name -> tag id -> observation (``03_markers/observations.json``)."""
