"""The predefined ArUco/AprilTag dictionaries of OpenCV and a tag's corners in its own frame."""

from __future__ import annotations

import cv2
import numpy as np

from limbscan.errors import ConfigError


def dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco/AprilTag dictionaries."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and
                  isinstance(getattr(cv2.aruco, n), int))


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary called ``name`` (e.g. ``DICT_4X4_50``)."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise ConfigError(f"unknown ArUco dictionary '{name}'",
                          f"use one of OpenCV's predefined names, e.g. {', '.join(dictionary_names()[:6])}")
    return cv2.aruco.getPredefinedDictionary(value)


def dictionary_size(dictionary: cv2.aruco.Dictionary) -> int:
    return int(dictionary.bytesList.shape[0])


def square_points(size: float) -> np.ndarray:
    """Corners of a tag of side ``size`` in its own frame, ArUco order (TL, TR, BR, BL)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
