"""Size and intrinsics of the frames stage frames writes (see :mod:`limbscan.frames`)."""

from __future__ import annotations

import logging
from pathlib import Path

from limbscan.errors import InputError
from limbscan.inputs import CameraIntrinsics

log = logging.getLogger(__name__)


def frames_camera(camera: CameraIntrinsics, source: Path, width: int, height: int,
                  camera_yaml: Path) -> CameraIntrinsics:
    """Intrinsics for upright frames of ``width`` x ``height`` (scaled when the size differs)."""
    if (camera.width, camera.height) == (width, height):
        return camera
    if (camera.width, camera.height) == (height, width):
        raise InputError(
            f"{camera_yaml} describes {camera.width}x{camera.height} images but the upright "
            f"frames of {source.name} are {width}x{height} (rotation metadata or EXIF "
            "orientation turned them)",
            f"calibrate the camera on upright {width}x{height} frames (limbscan calibrate), or "
            "rotate camera.yaml: swap width/height and fx/fy and move cx, cy with the rotation")
    if abs(camera.width / camera.height - width / height) > 0.01:
        raise InputError(
            f"{camera_yaml} describes {camera.width}x{camera.height} images but {source.name} "
            f"gives {width}x{height} frames (a different aspect ratio)",
            "use the camera.yaml calibrated for this camera mode (resolution/crop)")
    log.info("scaling %s from %dx%d to the %dx%d frames", camera_yaml.name, camera.width,
             camera.height, width, height)
    return camera.scaled(width, height)


def output_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    if max_side <= 0 or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def output_camera(camera: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """``camera`` scaled to frames of ``width`` x ``height`` (itself when the size is its own)."""
    return camera.scaled(width, height) if (width, height) != (camera.width, camera.height) \
        else camera
