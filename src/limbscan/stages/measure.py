"""Stage `measure`: ROI volume, surface area, axial perimeters, exports.

Reads ``scan.smooth_mesh`` (06_mesh/limb.ply) and the ROI / limb type from
``scan.yaml``; writes ``scan.measurements_json``, ``scan.measurements_csv``,
``scan.measure_report`` and ``scan.measure_plot`` (07_measure/), and publishes to
``result/``: ``limb.ply``, ``limb.stl``, ``limb.obj`` (the smoothed limb in the axial
frame, mm), ``limb_roi.ply``/``limb_roi.stl`` (the watertight ROI, capped at the cut)
and ``measurements.json``/``measurements.csv``. See :mod:`limbscan.measurement`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import trimesh

from limbscan.config import PipelineConfig, to_dict
from limbscan.errors import InputError, StageError
from limbscan.fileio import atomic_path, write_json, write_text
from limbscan.inputs import ScanInput
from limbscan.measurement import (
    Measurements,
    cut_roi_axial,
    load_mesh,
    measure_cut,
    plot_measurements,
)
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)

RESULT_MESHES = ("limb.ply", "limb.stl", "limb.obj")
RESULT_ROI_MESHES = ("limb_roi.ply", "limb_roi.stl")


def export_mesh(mesh: trimesh.Trimesh, path: Path) -> None:
    """Write a mesh atomically, its format from the suffix."""
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=Path(path).suffix.lstrip(".").lower())


def measurements_document(m: Measurements, scan_input: ScanInput | None, source: str
                          ) -> dict[str, Any]:
    doc = m.to_json()
    doc["units"] = {"volume": "mL", "surface_area": "cm^2", "lengths": "mm", "areas": "mm^2"}
    doc["source_mesh"] = source
    if scan_input is not None:
        doc["limb"] = scan_input.info.limb
        doc["roi_spec"] = to_dict(scan_input.info.roi)
        doc["subject"] = scan_input.info.subject
    return doc


def measure(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.measure
    src = scan.smooth_mesh
    if not src.is_file():
        raise StageError("measure", f"the smoothed mesh {src} is missing",
                         "run stage smooth first (limbscan run --from smooth)")
    start = time.perf_counter()
    roi = scan_input.info.roi
    try:
        mesh = load_mesh(src)
        cut = cut_roi_axial(mesh, roi, cfg.axis)
        m = measure_cut(cut, cfg.n_slices, cfg.axis)
    except InputError as exc:
        where = f" ({scan_input.scan_yaml})" if scan_input.scan_yaml else ""
        raise StageError("measure", exc.message,
                         (exc.hint or "") + f"; the ROI comes from scan.yaml 'roi'{where}") from exc
    seconds = time.perf_counter() - start
    doc = measurements_document(m, scan_input, str(src))
    write_json(scan.measurements_json, doc)
    write_text(scan.measurements_csv, m.to_csv())
    limb_ax = _axial(mesh, cut.frame)
    plot_measurements(limb_ax, m, scan.measure_plot,
                      title=f"{scan_input.folder.name} ({scan_input.info.limb})")
    # published results
    for name in RESULT_MESHES:
        export_mesh(limb_ax, scan.result_file(name))
    for name in RESULT_ROI_MESHES:
        export_mesh(cut.mesh, scan.result_file(name))
    write_json(scan.result_file("measurements.json"), doc)
    write_text(scan.result_file("measurements.csv"), m.to_csv())
    report = {
        "source": str(src),
        "config": to_dict(cfg),
        "roi_spec": to_dict(roi),
        "limb": scan_input.info.limb,
        "mesh": {"faces": len(mesh.faces), "watertight": bool(mesh.is_watertight)},
        "roi_mesh": {"faces": len(cut.mesh.faces), "watertight": bool(cut.mesh.is_watertight),
                     "cap_faces": cut.n_cap_faces},
        "seconds": round(seconds, 3),
        "results": [str(scan.result_file(n)) for n in
                    (*RESULT_MESHES, *RESULT_ROI_MESHES, "measurements.json",
                     "measurements.csv")],
        "measurements": doc,
    }
    write_json(scan.measure_report, report)
    log.info("ROI %.1f mm: volume %.2f mL, surface %.1f cm^2, perimeters %.1f..%.1f mm",
             m.roi_length_mm, m.volume_ml, m.surface_area_cm2,
             min(s.perimeter_mm for s in m.slices), max(s.perimeter_mm for s in m.slices))
    return {"volume_ml": round(m.volume_ml, 3), "roi_length_mm": round(m.roi_length_mm, 1),
            "surface_area_cm2": round(m.surface_area_cm2, 2),
            "perimeters_mm": [round(s.perimeter_mm, 1) for s in m.slices]}


def _axial(mesh: trimesh.Trimesh, frame: Any) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(frame)
    return out
