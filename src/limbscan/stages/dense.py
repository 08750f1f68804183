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
from typing import Any

import trimesh

from limbscan.config import DenseConfig, PipelineConfig
from limbscan.dense.builtin import DenseResult, builtin_params, reconstruct
from limbscan.dense.model import load_sfm_views, sfm_points
from limbscan.dense.openmvs import OpenMVSJob, choose_backend, find_openmvs, prepare, run_openmvs
from limbscan.dense.previews import depth_preview
from limbscan.errors import StageError
from limbscan.fileio import write_image
from limbscan.inputs import ScanInput
from limbscan.memory import PeakMemory
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)


def write_outputs(scan: ScanFolder, result: DenseResult, previews: int = 4) -> None:
    scan.save_dense_points(result.points, result.colors)
    scan.save_dense_mesh(result.mesh)
    if result.depths:
        step = max(1, len(result.depths) // previews)
        for dm in result.depths[::step][:previews]:
            write_image(scan.dense_previews_dir / f"{Path(dm.name).stem}_depth.png", depth_preview(dm))


def _run_builtin(scan: ScanFolder, cfg: DenseConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    rec = scan.load_sfm_model()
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
    versions = run_openmvs(job, tools, lambda tool: scan.tool_log("dense", tool))
    shutil.copy2(job.dense_points, scan.dense_points)
    mesh = trimesh.load(str(job.mesh), process=True, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise StageError("dense", f"OpenMVS wrote an empty mesh {job.mesh}",
                         f"see {scan.tool_log('dense', 'ReconstructMesh')}")
    scan.save_dense_mesh(mesh)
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
    scan.save_report("dense", report)
    return {k: report[k] for k in ("backend", "mesh_faces", "watertight", "peak_memory_mb")
            if k in report} | {"depth_maps": report.get("depth_maps"), "seconds": report["times_s"]}
