"""Stage D's model as the dense stage's input: registered images as :class:`View` objects
and the well-observed sparse points."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from limbscan.dense.views import View
from limbscan.errors import InputError, StageError
from limbscan.logs import progress

if TYPE_CHECKING:
    import pycolmap


def load_sfm_views(rec: pycolmap.Reconstruction, model_dir: Path, images_dir: Path,
                   masks_dir: Path) -> list[View]:
    """The registered images of the COLMAP model ``rec`` (read from ``model_dir``) as
    :class:`View` objects (PINHOLE cameras, OpenCV's pixel convention)."""
    from limbscan.sfm.camera import opencv_calibration  # imports pycolmap

    images = sorted(rec.images.values(), key=lambda im: im.name)
    images = [im for im in images if im.has_pose]
    if not images:
        raise StageError("dense", f"the SfM model {model_dir} has no registered images",
                         "rerun the sfm stage (see 04_sfm/report.json)")
    views: list[View] = []
    for im in progress(images, "loading views"):
        cam = rec.cameras[im.camera_id]
        if cam.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise StageError("dense", f"camera {im.camera_id} of {model_dir} is {cam.model_name}",
                             "the sfm stage must write undistorted PINHOLE cameras")
        img_path = images_dir / im.name
        mask_path = masks_dir / im.name
        raw = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if raw is None:
            raise InputError(f"cannot read image {img_path}", "rerun the sfm stage (--from sfm)")
        image = np.asarray(raw, dtype=np.uint8)
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError(f"cannot read mask {mask_path}", "rerun the sfm stage (--from sfm)")
        if mask.shape != image.shape[:2]:
            raise InputError(f"mask {mask_path} is {mask.shape[1]}x{mask.shape[0]} but its image is "
                             f"{image.shape[1]}x{image.shape[0]}", "rerun the masks and sfm stages")
        pose = im.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        views.append(View(im.name, image, mask > 127, opencv_calibration(cam), R, t))
    return views


def sfm_points(rec: pycolmap.Reconstruction, max_error_px: float = 2.0, min_track: int = 3
               ) -> np.ndarray:
    """The SfM model's well-observed 3-D points (3 x N, the model's frame)."""
    pts = [p.xyz for p in rec.points3D.values()
           if p.error <= max_error_px and p.track.length() >= min_track]
    return np.asarray(pts, np.float64).reshape(-1, 3).T
