"""The predefined ArUco/AprilTag dictionaries of OpenCV and a tag's corners in its own frame."""

from __future__ import annotations

import cv2
import numpy as np

from limbscan.inputs import check_dictionary


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary called ``name`` (e.g. ``DICT_4X4_50``)."""
    return cv2.aruco.getPredefinedDictionary(check_dictionary(name))


def dictionary_size(dictionary: cv2.aruco.Dictionary) -> int:
    return int(dictionary.bytesList.shape[0])


def square_points(size: float) -> np.ndarray:
    """Corners of a tag of side ``size`` in its own frame, ArUco order (TL, TR, BR, BL)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
