"""Reading stage C's outputs: ``03_markers/map.json``, ``cameras.json`` and ``observations.json``.

Stage B (the masks' prior) and stage D (alignment, and the adjustment with the corners
or anchoring) read them; stage C (:mod:`limbscan.stages.markers`) writes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limbscan.fileio import read_json


@dataclass(frozen=True)
class MarkerPose:
    """A camera pose from the marker map: x_cam = R X_world + t (mm, marker frame)."""

    R: np.ndarray
    t: np.ndarray
    n_tags: int = 0
    """Tags the marker stage saw in this frame."""
    rms_px: float = 0.0
    """The frame's corner reprojection RMS in the marker map (px)."""

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(-self.R.T @ self.t)

    @property
    def axis(self) -> np.ndarray:
        """Viewing direction (the camera's +z) in the world frame."""
        return np.asarray(self.R[2])


def load_marker_poses(path: Path) -> dict[str, MarkerPose]:
    """Read ``03_markers/cameras.json`` into name -> pose (frames without markers are absent)."""
    data = read_json(path)
    frames = data.get("frames", {}) if isinstance(data, dict) else {}
    out = {}
    for name, entry in frames.items():
        R = np.asarray(entry["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(entry["t"], dtype=np.float64).reshape(3)
        out[name] = MarkerPose(R, t, int(entry.get("n_tags", 0)), float(entry.get("rms_px", 0.0)))
    return out


def load_marker_corners(path: Path) -> tuple[float, dict[int, np.ndarray]]:
    """Read ``03_markers/map.json``: the marker side (mm) and id -> 4x3 corners (mm, marker
    frame, ArUco order)."""
    data = read_json(path)
    markers = data.get("markers", {}) if isinstance(data, dict) else {}
    corners = {int(k): np.asarray(v["corners_mm"], np.float64).reshape(4, 3)
               for k, v in markers.items()}
    return float(data["size_mm"]), corners


def load_marker_observations(path: Path) -> dict[str, dict[int, np.ndarray]]:
    """Read ``03_markers/observations.json``: frame name -> tag id -> 4x2 corners (pinhole
    pixels, OpenCV convention, ArUco order) that the marker map was solved from."""
    data = read_json(path)
    frames = data.get("frames", {}) if isinstance(data, dict) else {}
    return {name: {int(i): np.asarray(v["corners_px"], np.float64).reshape(4, 2)
                   for i, v in tags.items()} for name, tags in frames.items()}
