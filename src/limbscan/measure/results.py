"""Stage measure's documents and exported meshes: the measurements document, the report
and the meshes published to ``result/``."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import trimesh

from limbscan import __version__
from limbscan.config import MeasureConfig, to_dict
from limbscan.errors import InputError
from limbscan.inputs import RoiSpec, ScanInfo, ScanInput
from limbscan.measure.aop import write_aop
from limbscan.measure.figures import Measurements
from limbscan.measure.roi import RoiCut

log = logging.getLogger(__name__)

AOP_SIDES = {"left": "LEFT", "right": "RIGHT"}
AOP_CONVENTION = (
    "units: mm, angles in degrees; z = 0 at the distal end, z grows proximally along the "
    "limb axis",
    "frame: the axial frame of result/limb.ply (mm; base-normal: the marker frame, z up "
    "from the marker plane) turned 180 deg about x and moved: x = x_ax - cx, "
    "y = -(y_ax - cy), z = distal - z_ax (a rotation: the side is kept)",
    "radii: the outermost crossing of each spoke with the section (undercuts flattened)",
)
"""The AOP comment lines that state its axes and units (docs/outputs.md)."""


def measurements_document(m: Measurements, scan_input: ScanInput | None, source: str
                          ) -> dict[str, Any]:
    doc = m.to_json()
    doc["units"] = {"volume": "mL", "surface_area": "cm^2", "lengths": "mm", "areas": "mm^2"}
    doc["source_mesh"] = source
    if scan_input is not None:
        doc["limb"] = scan_input.info.limb
        doc["side"] = scan_input.info.side
        doc["roi_spec"] = to_dict(scan_input.info.roi)
        doc["subject"] = scan_input.info.subject
    return doc


def axial_mesh(mesh: trimesh.Trimesh, frame: Any) -> trimesh.Trimesh:
    """A copy of ``mesh`` moved into the axial frame ``frame`` (4x4)."""
    out = mesh.copy()
    out.apply_transform(frame)
    return out


def measure_report(source: str, cfg: MeasureConfig, roi: RoiSpec, limb: str,
                   mesh: trimesh.Trimesh, cut: RoiCut, seconds: float, results: list[str],
                   doc: dict[str, Any], aop: dict[str, Any] | None = None) -> dict[str, Any]:
    """Stage measure's report: its inputs, the meshes, the published results and ``doc``."""
    return {
        "source": source,
        "config": to_dict(cfg),
        "roi_spec": to_dict(roi),
        "limb": limb,
        "mesh": {"faces": len(mesh.faces), "watertight": bool(mesh.is_watertight)},
        "roi_mesh": {"faces": len(cut.mesh.faces), "watertight": bool(cut.mesh.is_watertight),
                     "cap_faces": cut.n_cap_faces},
        "seconds": round(seconds, 3),
        "results": results,
        "measurements": doc,
        "aop": aop or {},
    }


def export_aop(limb_ax: trimesh.Trimesh, cut: RoiCut, info: ScanInfo, cfg: MeasureConfig,
               source: str) -> tuple[str | None, dict[str, Any]]:
    """``result/limb.aop``'s text for the ROI (distal end to the cut) of ``limb_ax`` and a
    summary for the report. The side comes from ``scan.yaml`` ``side``; its landmarks
    are ``roi.landmark_mm`` (as ``ROI``) and the levels given as points. A limb that the
    format cannot hold (its axis leaves a large section) gives no file (None) and the
    reason in the summary, not a failed stage."""
    side = AOP_SIDES.get(info.side, "NONE")
    frame = np.asarray(cut.frame, dtype=np.float64)
    points = {"ROI": info.roi.landmark_mm} if info.roi.landmark_mm is not None else {}
    points.update({n: v for n, v in info.roi.named_levels() if isinstance(v, tuple)})
    marks = {n: [(frame @ np.array([*p, 1.0]))[:3].tolist()] for n, p in points.items()}
    comments = [f"limbscan {__version__}: {source}", *AOP_CONVENTION]
    try:
        shape, text = write_aop(limb_ax, None, None, cfg.aop_spokes, side, marks, comments,
                                slice_mm=cfg.aop_slice_mm,
                                length_mm=cut.distal_height_mm - cut.cut_height_mm,
                                distal_height_mm=cut.distal_height_mm)
    except InputError as exc:
        log.warning("no limb.aop: %s", exc.one_line())
        return None, {"error": exc.one_line()}
    return text, {"slices": len(shape.heights_mm), "spokes": len(shape.angles_deg),
                  "slice_mm": shape.slice_spacing_mm, "side": side,
                  "landmarks": sorted(marks), "length_mm": float(shape.heights_mm[-1]),
                  "volume_ml": shape.volume_mm3() / 1000.0,
                  "off_axis_slices": shape.off_axis_slices}
