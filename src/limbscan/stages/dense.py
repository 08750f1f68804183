"""Stage E `dense`: dense surface reconstruction (built-in CPU backend or OpenMVS).

Reads the aligned COLMAP model of stage D (marker frame, mm, PINHOLE camera) with
its undistorted images and masks; writes ``points.ply``, ``mesh.ply`` (raw mesh,
mm, marker frame), ``report.json`` and depth-map previews.
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import trimesh

from limbscan.config import DenseConfig, PipelineConfig
from limbscan.dense.builtin import BuiltinParams, DenseResult, reconstruct
from limbscan.dense.openmvs import OpenMVSJob, choose_backend, find_openmvs, prepare, run_openmvs
from limbscan.dense.stereo import DepthMap
from limbscan.dense.views import View
from limbscan.errors import InputError, StageError
from limbscan.fileio import atomic_path, write_image, write_json
from limbscan.inputs import ScanInput
from limbscan.logs import progress
from limbscan.runner import PeakMemory
from limbscan.scanfolder import ScanFolder

if TYPE_CHECKING:
    import pycolmap

log = logging.getLogger(__name__)


def builtin_params(cfg: DenseConfig) -> BuiltinParams:
    return BuiltinParams(max_image_size=cfg.max_image_size, num_views=cfg.num_views,
                         pairs_per_view=cfg.pairs_per_view,
                         pair_angle_max_deg=cfg.pair_angle_max_deg, carve_views=cfg.carve_views,
                         carve_votes=cfg.carve_votes,
                         voxel_mm=cfg.voxel_mm, band_in_mm=cfg.band_mm,
                         silhouette_margin_px=cfg.silhouette_margin_px, z_min_mm=cfg.z_min_mm)


def read_sfm_model(model_dir: Path) -> pycolmap.Reconstruction:
    """The COLMAP model of stage D (a one-line error when it is missing)."""
    import pycolmap

    if not model_dir.is_dir():
        raise InputError(f"no SfM model at {model_dir}", "run the sfm stage first (--from sfm)")
    return pycolmap.Reconstruction(str(model_dir))


def load_sfm_views(rec: pycolmap.Reconstruction, model_dir: Path, images_dir: Path,
                   masks_dir: Path) -> list[View]:
    """The registered images of the COLMAP model ``rec`` (read from ``model_dir``) as
    :class:`View` objects (PINHOLE cameras, OpenCV's pixel convention)."""
    from limbscan.colmap_sfm import opencv_calibration  # imports pycolmap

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


def depth_preview(dm: DepthMap) -> np.ndarray:
    """Colour-mapped depth (near = red), black where no depth."""
    d = dm.depth
    valid = d > 0
    out = np.zeros((*d.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        col = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_JET)
        out[valid] = col[valid]
    return out


def write_outputs(scan: ScanFolder, result: DenseResult, previews: int = 4) -> None:
    cloud = trimesh.PointCloud(result.points, colors=result.colors)
    with atomic_path(scan.dense_points) as tmp:
        cloud.export(str(tmp), file_type="ply")
    with atomic_path(scan.dense_mesh) as tmp:
        result.mesh.export(str(tmp), file_type="ply")
    if result.depths:
        step = max(1, len(result.depths) // previews)
        for dm in result.depths[::step][:previews]:
            write_image(scan.dense_previews_dir / f"{Path(dm.name).stem}_depth.png", depth_preview(dm))


def _run_builtin(scan: ScanFolder, cfg: DenseConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    rec = read_sfm_model(scan.sfm_model_dir)
    views = load_sfm_views(rec, scan.sfm_model_dir, scan.sfm_images_dir, scan.sfm_masks_dir)
    sparse = sfm_points(rec)
    load_s = time.perf_counter() - t0
    result = reconstruct(views, builtin_params(cfg), sparse)
    result.report["times_s"]["load_s"] = round(load_s, 2)
    write_outputs(scan, result)
    return result.report


def _run_openmvs(scan: ScanFolder, cfg: DenseConfig, config: PipelineConfig) -> dict[str, Any]:
    tools = find_openmvs(required=True)
    assert tools is not None  # required=True raises instead
    job = OpenMVSJob(scan.stage_dir("dense") / "openmvs", cfg.openmvs_resolution_level,
                     cfg.openmvs_max_resolution, config.runtime.n_threads())
    t0 = time.perf_counter()
    prepare(job, scan.sfm_model_dir, scan.sfm_images_dir, scan.sfm_masks_dir)
    versions = run_openmvs(job, tools, scan.logs_dir)
    shutil.copy2(job.dense_points, scan.dense_points)
    mesh = trimesh.load(str(job.mesh), process=True, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise StageError("dense", f"OpenMVS wrote an empty mesh {job.mesh}",
                         "see logs/05_dense_ReconstructMesh.log")
    with atomic_path(scan.dense_mesh) as tmp:
        mesh.export(str(tmp), file_type="ply")
    return {"backend": "openmvs", "versions": versions, "mesh_vertices": len(mesh.vertices),
            "mesh_faces": len(mesh.faces), "watertight": bool(mesh.is_watertight),
            "times_s": {"total_s": round(time.perf_counter() - t0, 2)}}


def reconstruct_dense(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.dense
    backend = choose_backend(cfg.backend, find_openmvs(required=False) is not None)
    log.info("dense: %s backend", backend)
    with PeakMemory() as mem:
        report = _run_builtin(scan, cfg) if backend == "builtin" else _run_openmvs(scan, cfg, config)
    report["peak_memory_mb"] = round(mem.peak_mb, 1)
    write_json(scan.dense_report, report)
    return {k: report[k] for k in ("backend", "mesh_faces", "watertight", "peak_memory_mb")
            if k in report} | {"depth_maps": report.get("depth_maps"), "seconds": report["times_s"]}
