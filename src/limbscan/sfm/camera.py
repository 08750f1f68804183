"""The frames' intrinsics and COLMAP's pixel convention (stage D).

limbscan's intrinsics are OpenCV's (pixel centres at integer coordinates); COLMAP puts
the image corner at (0, 0), so its principal point is the OpenCV one plus 0.5 px.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from limbscan.inputs import CameraIntrinsics


def colmap_params(cam: CameraIntrinsics) -> list[float]:
    """PINHOLE parameters in COLMAP's pixel convention (corner at 0, 0)."""
    return [cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5]


def opencv_calibration(cam: pycolmap.Camera) -> np.ndarray:
    """The calibration matrix of a COLMAP camera in OpenCV's pixel convention (pixel
    centres at integers): the inverse of :func:`colmap_params`."""
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    K[:2, 2] -= 0.5
    return K
