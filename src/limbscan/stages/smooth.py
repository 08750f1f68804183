"""Stage F `smooth`: clean-up, base removal and surface-preserving Laplacian smoothing.

Reads ``scan.dense_mesh`` (05_dense/mesh.ply: mm, marker frame, z up from the base)
and writes ``scan.smooth_mesh`` (06_mesh/limb.ply: the watertight limb above the base)
and ``scan.smooth_report``. The mesh work is :func:`limbscan.smooth.mesh.smooth_limb`.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

from limbscan.config import PipelineConfig, to_dict
from limbscan.errors import StageError
from limbscan.inputs import ScanInput
from limbscan.measure.meshes import boundary_loops
from limbscan.scanfolder import ScanFolder
from limbscan.smooth.mesh import smooth_limb

log = logging.getLogger(__name__)


def smooth(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.smooth
    if "pymeshlab" not in sys.modules:
        # PyMeshLab's OpenMP reads this when it is loaded (1 thread is fastest on small
        # shared machines; OMP_WAIT_POLICY=PASSIVE is set by limbscan/__init__.py)
        os.environ.setdefault("OMP_NUM_THREADS", str(config.runtime.n_threads()))
    src = scan.dense_mesh
    raw = scan.load_dense_mesh()
    log.info("smoothing %s (%d faces): %d iterations, max normal angle %.0f deg",
             src.name, len(raw.faces), cfg.iterations, cfg.angle_deg)
    result = smooth_limb(raw, cfg)
    mesh = result.mesh
    report = {"config": to_dict(cfg), "source": str(src), **result.report}
    if not mesh.is_watertight:
        loops, _ = boundary_loops(mesh)
        largest = max((len(lp) for lp in loops), default=0)
        scan.save_report("smooth", report)
        raise StageError("smooth", f"the smoothed limb still has {len(loops)} hole(s) "
                         f"(the largest bounded by {largest} edges), so its volume is undefined",
                         f"raise smooth.max_hole_edges (now {cfg.max_hole_edges}) above "
                         f"{largest}, or improve the dense reconstruction")
    scan.save_limb_mesh(mesh)
    scan.save_report("smooth", report)
    summary = {"faces": len(mesh.faces), "volume_ml": round(float(mesh.volume) / 1000.0, 2),
               "height_mm": round(float(mesh.vertices[:, 2].max()), 1)}
    log.info("smoothed limb: %d faces, %.1f mL, %.1f mm tall", summary["faces"],
             summary["volume_ml"], summary["height_mm"])
    return summary
