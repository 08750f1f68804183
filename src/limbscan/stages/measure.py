"""Stage `measure`: ROI volume, surface area, axial perimeters, exports.

Reads ``scan.smooth_mesh`` (06_mesh/limb.ply) and the ROI / limb type from
``scan.yaml``; writes ``scan.measurements_json``, ``scan.measurements_csv``,
``scan.measure_report`` and ``scan.measure_plot`` (07_measure/) and, beside them, the
files the runner publishes to ``result/`` once the stage is done: ``limb.ply``,
``limb.stl``, ``limb.obj`` (the smoothed limb in the axial frame, mm),
``limb_roi.ply``/``limb_roi.stl`` (the watertight ROI, capped at the cut),
``limb.aop`` (the ROI for socket CAD/CAM, :mod:`limbscan.measure.aop`) and
``measurements.json``/``measurements.csv`` (with the named levels, the residual limb
length and the shape class, :mod:`limbscan.measure.levels`). See :mod:`limbscan.measure`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

from limbscan.config import PipelineConfig
from limbscan.errors import InputError, StageError
from limbscan.inputs import ScanInput
from limbscan.measure.figures import measure_cut
from limbscan.measure.levels import measure_named_levels
from limbscan.measure.plot import plot_measurements
from limbscan.measure.results import (
    axial_mesh,
    export_aop,
    measure_report,
    measurements_document,
)
from limbscan.measure.roi import cut_roi_axial
from limbscan.scanfolder import (
    RESULT_AOP,
    RESULT_FILES,
    RESULT_MESHES,
    RESULT_ROI_MESHES,
    ScanFolder,
)

log = logging.getLogger(__name__)


def measure(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.measure
    src = scan.smooth_mesh
    start = time.perf_counter()
    mesh = scan.load_limb_mesh()
    roi = scan_input.info.roi
    try:
        cut = cut_roi_axial(mesh, roi, cfg.axis)
        m = measure_cut(cut, cfg.n_slices, cfg.axis)
        limb_ax = axial_mesh(mesh, cut.frame)
        levels = measure_named_levels(limb_ax, roi, cut.frame, cut.distal_height_mm,
                                      cut.cut_height_mm, cfg.level_step_mm)
        m = dataclasses.replace(m, levels=levels)
    except InputError as exc:
        where = f" ({scan_input.scan_yaml})" if scan_input.scan_yaml else ""
        raise StageError("measure", exc.message,
                         (exc.hint or "") + f"; the ROI comes from scan.yaml 'roi'{where}") from exc
    seconds = time.perf_counter() - start
    doc = measurements_document(m, scan_input, str(src))
    scan.save_measurements(doc, m.to_csv())
    aop_text, aop = export_aop(limb_ax, cut, scan_input.info, cfg, str(src))
    if aop_text is not None:
        scan.save_aop(aop_text)
    plot_measurements(limb_ax, m, scan.measure_plot,
                      title=f"{scan_input.folder.name} ({scan_input.info.limb})")
    # published results
    for name in RESULT_MESHES:
        scan.save_result_mesh(name, limb_ax)
    for name in RESULT_ROI_MESHES:
        scan.save_result_mesh(name, cut.mesh)
    results = [str(scan.result_file(n)) for n in RESULT_FILES
               if n != RESULT_AOP or aop_text is not None]
    scan.save_report("measure", measure_report(str(src), cfg, roi, scan_input.info.limb,
                                                   mesh, cut, seconds, results, doc, aop))
    log.info("ROI %.1f mm: volume %.2f mL, surface %.1f cm^2, perimeters %.1f..%.1f mm; "
             "residual limb %.1f mm (%s)", m.roi_length_mm, m.volume_ml, m.surface_area_cm2,
             min(s.perimeter_mm for s in m.slices), max(s.perimeter_mm for s in m.slices),
             levels.residual_limb_length_mm, levels.shape_class)
    return {"volume_ml": round(m.volume_ml, 3), "roi_length_mm": round(m.roi_length_mm, 1),
            "surface_area_cm2": round(m.surface_area_cm2, 2),
            "perimeters_mm": [round(s.perimeter_mm, 1) for s in m.slices],
            "residual_limb_length_mm": round(levels.residual_limb_length_mm, 1),
            "shape_class": levels.shape_class}
