"""Stage D `sfm`: pycolmap structure-from-motion, metrically aligned to the marker frame.

Reads the frames (01_frames), their masks (02_masks) and the marker-map camera
poses (03_markers); writes to 04_sfm/ the undistorted PINHOLE images and masks
COLMAP used, the database, the aligned model (``model/`` binary, ``model_txt/``,
``points.ply``; marker frame, mm), ``cameras.png`` and ``report.json``.

The mapping strategies and refinements are :mod:`limbscan.sfm.reconstruct`'s; with
``sfm.refine: markers`` (the default) the model is adjusted together with the marker
corners each frame saw (03_markers/observations.json, the map's corners held).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig, SfmConfig
from limbscan.errors import ConfigError, InputError, StageError
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.masks.export import export_masks_colmap
from limbscan.scanfolder import ScanFolder
from limbscan.sfm import reconstruct as sr
from limbscan.sfm import toollog
from limbscan.sfm.images import prepare_images
from limbscan.sfm.model import plot_model

STAGE = "sfm"


def _frame_camera(scan: ScanFolder, scan_input: ScanInput, first_frame: Path) -> CameraIntrinsics:
    img = cv2.imread(str(first_frame), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read frame {first_frame}", "re-run the frames stage (--from frames)")
    h, w = img.shape[:2]
    cam = scan.load_frames_camera()
    source = str(scan.frames_camera)
    if cam is None:
        cam = scan_input.camera.scaled(w, h)
        source = str(scan_input.camera_yaml)
    if (cam.width, cam.height) != (w, h):
        raise StageError(STAGE, f"intrinsics in {source} are for {cam.width}x{cam.height} but the "
                         f"frames are {w}x{h}", "re-run the frames stage (--from frames)")
    return cam


def _check_init_pair(cfg: SfmConfig, names: list[str]) -> None:
    if not cfg.init_pair:
        return
    if len(cfg.init_pair) != 2:
        raise ConfigError(f"'sfm.init_pair' needs two frame names, got {list(cfg.init_pair)}")
    missing = [n for n in cfg.init_pair if n not in names]
    if missing:
        raise ConfigError(f"'sfm.init_pair': no frame named {', '.join(missing)}",
                          "use two file names from 01_frames/images/")


def _marker_corners(scan: ScanFolder) -> tuple[dict[str, dict[int, np.ndarray]],
                                               dict[int, np.ndarray]]:
    """Stage C's marker observations and the map's corners, for ``sfm.refine: markers``."""
    if not scan.marker_observations.is_file():
        raise StageError(STAGE, f"no marker observations ({scan.marker_observations})",
                         "re-run the markers stage (--from markers)")
    return scan.load_marker_observations(), scan.load_marker_map().corners


def reconstruct_sparse(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput
                       ) -> dict[str, Any]:
    cfg = config.sfm
    threads = config.runtime.n_threads()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    frames = scan.frame_paths()
    if len(frames) < 3:
        raise StageError(STAGE, f"only {len(frames)} frames in {scan.frames_dir}",
                         "re-run the frames stage (--from frames) with more frames")
    masks = [scan.mask_path(f) for f in frames]
    missing = [m for m in masks if not m.is_file()]
    if missing:
        raise StageError(STAGE, f"{len(missing)} frames have no mask (e.g. {missing[0]})",
                         "re-run the masks stage (--from masks)")
    if not scan.marker_cameras.is_file():
        raise StageError(STAGE, f"no marker-map cameras ({scan.marker_cameras})",
                         "re-run the markers stage (--from markers)")
    poses = scan.load_marker_poses()
    names = [f.name for f in frames]
    posed = [n for n in names if n in poses]
    if len(posed) < 3:
        raise StageError(STAGE, f"only {len(posed)} frames have a marker-map pose in "
                         f"{scan.marker_cameras}; at least 3 are needed for the metric alignment",
                         "film the marker base in more frames (markers visible, in focus)")
    camera = _frame_camera(scan, scan_input, frames[0])
    _check_init_pair(cfg, names)

    out = scan.stage_dir(STAGE)
    colmap_log = scan.tool_log(STAGE, "colmap")
    database = scan.sfm_database
    if database.exists():
        database.unlink()
    with toollog.colmap_log(colmap_log):
        pinhole = prepare_images(frames, masks, camera, scan.sfm_images_dir, scan.sfm_masks_dir)
        timings["prepare_s"] = time.perf_counter() - t0

        t = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=out, prefix=".sift_input") as tmp:
            export_masks_colmap(scan.sfm_masks_dir, Path(tmp) / "masks")
            sr.detect_features(database, scan.sfm_images_dir, scan.sfm_masks_dir, names,
                               Path(tmp) / "masks", Path(tmp) / "images", pinhole, cfg, threads)
        timings["extract_s"] = time.perf_counter() - t

        model = sr.map_sparse(database, scan.sfm_images_dir, out, scan.sfm_pairs, names, poses,
                              cfg, threads, timings)

        sr.refine_keypoints(model, scan.sfm_images_dir, cfg, threads, timings)
        observations, corners = _marker_corners(scan) if cfg.refine == "markers" else ({}, {})
        sr.refine_with_markers(model, poses, observations, corners, cfg, threads, timings)

    t = time.perf_counter()
    scan.save_sfm_model(model.rec)
    plot_model(model.rec, scan.sfm_plot)
    timings["write_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0

    report = sr.sparse_report(model, names, poses, camera, pinhole, database, cfg, timings,
                              colmap_log)
    scan.save_report(STAGE, report)
    return sr.summary(report, model, cfg)
