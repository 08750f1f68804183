"""Stage measure's documents and exported meshes: the measurements document, the report
and the meshes published to ``result/``."""

from __future__ import annotations

from typing import Any

import trimesh

from limbscan.config import MeasureConfig, to_dict
from limbscan.inputs import RoiSpec, ScanInput
from limbscan.measure.figures import Measurements
from limbscan.measure.roi import RoiCut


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


def axial_mesh(mesh: trimesh.Trimesh, frame: Any) -> trimesh.Trimesh:
    """A copy of ``mesh`` moved into the axial frame ``frame`` (4x4)."""
    out = mesh.copy()
    out.apply_transform(frame)
    return out


def measure_report(source: str, cfg: MeasureConfig, roi: RoiSpec, limb: str,
                   mesh: trimesh.Trimesh, cut: RoiCut, seconds: float, results: list[str],
                   doc: dict[str, Any]) -> dict[str, Any]:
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
    }
