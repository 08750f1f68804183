"""Accuracy of `measure` and the effect of stage `smooth` on the ground-truth phantoms.

For every parametric phantom of ``limbscan.synth`` (the very mesh written as
``ground_truth/limb.ply``):

* measurement accuracy: the whole-limb volume against the phantom's analytic volume
  (``analytic_volume_mm3`` of ``ground_truth/phantom.json``), and the perimeters of the
  10 slices of an ROI of 80 % of the limb against the analytic perimeters of the
  continuous surface at those heights (numerical quadrature of the section curve);
* smoothing: stage smooth's mesh work (``smooth_limb``) with the paper's parameters
  (20 iterations, 90 degrees), for each ``--refine`` value (``none`` = the ground
  truth's own tessellation): change of the ROI volume, of the perimeters at the ROI's
  own slices (the ROI re-derived on the smoothed mesh, as the pipeline does) and at the
  same heights, and run time.

With ``--dense-mesh MESH --scan SCAN``, also runs stage smooth's mesh work on a real
dense mesh of a synthetic scan (e.g. ``05_dense/mesh.ply``) and compares its ROI
(``--roi-length`` from the distal end) with the same ROI of the scan's
``ground_truth/limb.ply``.

Writes ``bench_measure.json`` and ``bench_measure.md`` to ``--out``.

    python scripts/bench_measure.py --refine none 0.75 --out bench
    python scripts/bench_measure.py --phantoms --dense-mesh WORK/05_dense/mesh.ply \
        --scan /tmp/limbscan-cache/tt-conical-ci-0 --roi-length 150 --out /tmp/bm
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import integrate

from limbscan.config import SmoothConfig
from limbscan.inputs import RoiSpec
from limbscan.measure.figures import measure_mesh, slice_perimeters
from limbscan.smooth.mesh import smooth_limb
from limbscan.synth.phantoms import PARAMETRIC, SHAPES, ParametricShape, get_phantom


def analytic_perimeter(shape: ParametricShape, z: float) -> float:
    if z <= shape.body_mm:
        rho = float(shape.rho(np.array(z)))
    else:
        a, c, th0 = shape.cap_ellipse()
        z0 = shape.body_mm - c * math.sin(th0)
        rho = a * math.cos(math.asin(min(1.0, (z - z0) / c)))
    dent = shape.dent

    def point(phi: float) -> tuple[float, float]:
        f = 1.0 if dent is None else \
            1.0 - dent.depth * float(dent.b(np.array(z))) * float(dent.w(np.array(phi)))
        return (rho * f * math.cos(phi) * shape.scale_x, rho * f * math.sin(phi) * shape.scale_y)

    def speed(phi: float, d: float = 1e-6) -> float:
        (x1, y1), (x2, y2) = point(phi - d), point(phi + d)
        return math.hypot(x2 - x1, y2 - y1) / (2 * d)

    val, _ = integrate.quad(speed, 0.0, 2 * math.pi, limit=400, epsrel=1e-10)
    return float(val)


def pct(a: float, b: float) -> float:
    return 100.0 * (a / b - 1.0)


def bench_phantom(name: str, refines: list[float | None]) -> dict[str, Any]:
    ph = get_phantom(name)
    shape = SHAPES[name]
    mesh = ph.mesh
    out: dict[str, Any] = {"phantom": name, "faces": len(mesh.faces)}
    t = time.perf_counter()
    whole = measure_mesh(mesh, RoiSpec(), 10)
    roi = RoiSpec(length_mm=0.8 * ph.height_mm)
    gt = measure_mesh(mesh, roi, 10)
    out["measure_seconds"] = round(time.perf_counter() - t, 3)
    assert ph.analytic_volume_mm3 is not None
    out["volume_error_pct"] = pct(whole.volume_ml * 1000.0, ph.analytic_volume_mm3)
    per_err = [pct(s.perimeter_mm, analytic_perimeter(shape, s.height_mm)) for s in gt.slices]
    out["perimeter_error_pct"] = per_err
    out["perimeter_error_max_abs_pct"] = max(abs(e) for e in per_err)
    heights = [s.height_mm for s in gt.slices]
    out["smoothing"] = []
    for refine in refines:
        cfg = SmoothConfig(refine_edge_mm=refine)
        t = time.perf_counter()
        res = smooth_limb(mesh, cfg)
        seconds = time.perf_counter() - t
        sm = measure_mesh(res.mesh, roi, 10)
        same = slice_perimeters(res.mesh, heights)
        own = [pct(b.perimeter_mm, a.perimeter_mm) for a, b in zip(gt.slices, sm.slices,
                                                                     strict=True)]
        fixed = [pct(b.perimeter_mm, a.perimeter_mm) for a, b in zip(gt.slices, same,
                                                                       strict=True)]
        out["smoothing"].append({
            "config": dataclasses.asdict(cfg),
            "faces": len(res.mesh.faces),
            "seconds": round(seconds, 2),
            "timings": res.report.get("timings", {}),
            "roi_volume_change_pct": pct(sm.volume_ml, gt.volume_ml),
            "distal_end_change_mm": sm.distal_height_mm - gt.distal_height_mm,
            "perimeter_change_own_roi_pct": own,
            "perimeter_change_same_heights_pct": fixed,
            "perimeter_change_own_roi_max_abs_pct": max(abs(v) for v in own),
            "perimeter_change_same_heights_max_abs_pct": max(abs(v) for v in fixed),
            "displacement_mm": res.report.get("displacement_mm", {}),
        })
        print(f"{name} refine={refine}: {len(res.mesh.faces)} faces, {seconds:.1f} s, "
              f"dV {pct(sm.volume_ml, gt.volume_ml):+.4f} %, max |dP| own ROI "
              f"{max(abs(v) for v in own):.4f} %, same heights {max(abs(v) for v in fixed):.4f} %",
              file=sys.stderr)
    return out


def bench_dense(mesh_path: Path, scan: Path, roi_length: float | None,
                refines: list[float | None]) -> dict[str, Any]:
    from limbscan.inputs import InputFolder
    from limbscan.meshio import load_mesh

    raw = load_mesh(mesh_path)
    truth = InputFolder(scan)
    gt_mesh = load_mesh(truth.truth_mesh)
    roi = RoiSpec(length_mm=roi_length) if roi_length else truth.load_scan_info().roi
    gt = measure_mesh(gt_mesh, roi, 10)
    out: dict[str, Any] = {"dense_mesh": str(mesh_path), "scan": str(scan),
                           "faces": len(raw.faces), "roi": dataclasses.asdict(roi), "runs": []}
    for refine in refines:
        t = time.perf_counter()
        res = smooth_limb(raw, SmoothConfig(refine_edge_mm=refine))
        seconds = time.perf_counter() - t
        m = measure_mesh(res.mesh, roi, 10)
        same = slice_perimeters(res.mesh, [s.height_mm for s in gt.slices])
        run = {"refine_edge_mm": refine, "faces": len(res.mesh.faces), "seconds": round(seconds, 2),
               "cut_height_mm": res.report["above_base"]["cut_height_mm"],
               "open_bottom_up_to_mm": res.report.get("open_bottom_up_to_mm"),
               "volume_ml": m.volume_ml, "gt_volume_ml": gt.volume_ml,
               "volume_error_pct": pct(m.volume_ml, gt.volume_ml),
               "roi_length_mm": m.roi_length_mm, "gt_roi_length_mm": gt.roi_length_mm,
               "perimeter_error_pct": [pct(a.perimeter_mm, b.perimeter_mm)
                                       for a, b in zip(m.slices, gt.slices, strict=True)],
               "perimeter_error_same_heights_pct": [
                   pct(a.perimeter_mm, b.perimeter_mm)
                   for a, b in zip(same, gt.slices, strict=True)]}
        out["runs"].append(run)
        print(f"dense mesh refine={refine}: {run['faces']} faces, {seconds:.1f} s, ROI volume "
              f"{m.volume_ml:.2f} mL vs {gt.volume_ml:.2f} mL ({run['volume_error_pct']:+.3f} %)",
              file=sys.stderr)
    return out


def markdown(results: list[dict[str, Any]]) -> str:
    lines = ["# bench_measure", "",
             "## Measurement of the ground-truth meshes against the analytic phantoms", "",
             "| phantom | faces | volume error % | max abs perimeter error % |",
             "|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['phantom']} | {r['faces']} | {r['volume_error_pct']:+.4f} | "
                     f"{r['perimeter_error_max_abs_pct']:.4f} |")
    lines += ["", "## Stage smooth (20 iterations, 90 deg) on the ground-truth meshes", "",
              "| phantom | refine_edge_mm | faces | s | ROI volume change % | "
              "max abs perimeter change %, own ROI | same heights | distal end mm |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for s in r["smoothing"]:
            lines.append(
                f"| {r['phantom']} | {s['config']['refine_edge_mm']} | {s['faces']} | "
                f"{s['seconds']} | {s['roi_volume_change_pct']:+.4f} | "
                f"{s['perimeter_change_own_roi_max_abs_pct']:.4f} | "
                f"{s['perimeter_change_same_heights_max_abs_pct']:.4f} | "
                f"{s['distal_end_change_mm']:+.3f} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantoms", nargs="*", default=list(PARAMETRIC))
    ap.add_argument("--dense-mesh", type=Path, default=None,
                    help="a dense mesh (05_dense/mesh.ply) of the synthetic scan --scan")
    ap.add_argument("--scan", type=Path, default=None,
                    help="the synthetic scan folder holding ground_truth/limb.ply")
    ap.add_argument("--roi-length", type=float, default=None,
                    help="ROI length from the distal end for --dense-mesh (default: the "
                         "scan's scan.yaml roi)")
    ap.add_argument("--refine", nargs="+", default=["none", "0.5"],
                    help="refine_edge_mm values to try ('none' = no refinement)")
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    refines = [None if r == "none" else float(r) for r in args.refine]
    results = [bench_phantom(p, refines) for p in args.phantoms]
    args.out.mkdir(parents=True, exist_ok=True)
    text = markdown(results)
    doc: dict[str, Any] = {"phantoms": results}
    if args.dense_mesh is not None:
        if args.scan is None:
            ap.error("--dense-mesh needs --scan")
        dense = bench_dense(args.dense_mesh, args.scan, args.roi_length, refines)
        doc["dense"] = dense
        text += "\n## Stage smooth + measure on a dense mesh\n\n" + \
            f"{dense['dense_mesh']} ({dense['faces']} faces), ROI {dense['roi']} " \
            "vs the same ROI of the ground truth (perimeters at the ground truth's " \
            "slice heights)\n\n" + \
            "| refine_edge_mm | faces | s | cut mm | volume mL | truth mL | error % | " \
            "perimeter errors % |\n|---|---|---|---|---|---|---|---|\n"
        for r in dense["runs"]:
            text += (f"| {r['refine_edge_mm']} | {r['faces']} | {r['seconds']} | "
                     f"{r['cut_height_mm']:.1f} | {r['volume_ml']:.2f} | {r['gt_volume_ml']:.2f} | "
                     f"{r['volume_error_pct']:+.3f} | "
                     f"{' '.join(f'{v:+.2f}' for v in r['perimeter_error_same_heights_pct'])}"
                     " |\n")
    (args.out / "bench_measure.json").write_text(json.dumps(doc, indent=2) + "\n")
    (args.out / "bench_measure.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
