"""SIFT feature extraction into a COLMAP database (stage D)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pycolmap

from limbscan.inputs import CameraIntrinsics
from limbscan.sfm.camera import colmap_params


def extract_features(
    database: Path,
    images_dir: Path,
    names: Sequence[str],
    mask_view: Path | None,
    camera: CameraIntrinsics,
    max_image_size: int,
    max_num_features: int,
    threads: int,
    peak_threshold: float = 0.02 / 3,
    first_octave: int = -1,
) -> None:
    """SIFT on ``names`` into a new database, one shared PINHOLE camera."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{p:.10g}" for p in colmap_params(camera))
    if mask_view is not None:
        reader.mask_path = str(mask_view)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.num_threads = threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_num_features
    extraction.sift.peak_threshold = peak_threshold
    extraction.sift.first_octave = first_octave
    pycolmap.extract_features(database, images_dir, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
