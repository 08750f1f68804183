#!/usr/bin/env python3
"""Repeatability benchmark: N synthetic repeats of one phantom through the whole pipeline.

Renders a synthetic scan of phantom P with preset PRESET (``limbscan.synth.synthesize``,
as ``limbscan synth``) for seeds 0..N-1 (each seed a different camera path, blur, exposure
and noise of the same limb; cached in ``<out>/cache/``), runs the pipeline on each
(``limbscan.pipeline.run_scan``, as ``limbscan run``; work folders in ``<out>/work/``) and
then the repeatability figures of ``limbscan repeatability`` on the N result meshes with
the ground truth as the reference (they share the marker frame, so no alignment) inside
the scan's ROI. Writes ``<out>/repeatability_<phantom>.json`` (the command's figures).

    .venv/bin/python scripts/bench_repeatability.py --phantom tt-conical --repeats 5 --out bench
    .venv/bin/python scripts/bench_repeatability.py --preset video --duration 30 --out bench
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main() -> int:
    from limbscan.errors import LimbscanError
    from limbscan.fileio import write_json
    from limbscan.inputs import InputFolder, RoiSpec
    from limbscan.logs import setup_console
    from limbscan.pipeline import run_scan
    from limbscan.synth import synthesize
    from limbscan.validation.accuracy import CompareOptions
    from limbscan.validation.meshes import check_units, load_mesh
    from limbscan.validation.repeatability import repeatability
    from limbscan.validation.report import checks_table
    from limbscan.validation.thresholds import REPEAT_THRESHOLDS, evaluate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None,
                    help="video path length (s) passed to limbscan synth (default: the preset's)")
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    setup_console()
    meshes: list[Path] = []
    scans: list[InputFolder] = []
    t0 = time.perf_counter()
    for seed in range(args.repeats):
        tag = f"{args.phantom}-{args.preset}" + (f"-{args.duration:g}s" if args.duration else "")
        scan = InputFolder(args.out / "cache" / f"{tag}-{seed}")
        work = args.out / "work" / f"{tag}-{seed}"
        if not scan.has_ground_truth():
            try:
                synthesize(args.phantom, scan.folder, preset=args.preset, seed=seed,
                           duration_s=args.duration)
            except LimbscanError as exc:
                print(f"synth seed {seed} failed: {exc.one_line()}", file=sys.stderr)
                return exc.exit_code
        try:
            result = run_scan(scan.folder, work, preset=args.preset)
        except LimbscanError as exc:
            print(f"limbscan run on seed {seed} failed: {exc.one_line()}", file=sys.stderr)
            return exc.exit_code
        meshes.append(result.folder.result_file("limb.ply"))
        scans.append(scan)
    roi = scans[0].load_scan_info().roi
    # the scan's ROI cut: its height, else its length from the distal end
    options = CompareOptions(align=False, roi=RoiSpec(height_mm=roi.height_mm) if roi.height_mm is not None
                             else RoiSpec(length_mm=roi.length_mm))
    out = args.out / f"repeatability_{args.phantom}.json"
    try:
        repeats = [load_mesh(p, f"MESH {i + 1}") for i, p in enumerate(meshes)]
        for i, m in enumerate(repeats[1:], 2):
            check_units(m, repeats[0], str(meshes[i - 1]), str(meshes[0]), None)
        ref_path = scans[0].truth_mesh
        ref = load_mesh(ref_path, "REF")
        check_units(repeats[0], ref, str(meshes[0]), str(ref_path), None)
        rep = repeatability(repeats, [str(p) for p in meshes], ref, str(ref_path), options)
    except LimbscanError as exc:
        print(f"repeatability failed: {exc.one_line()}", file=sys.stderr)
        return exc.exit_code
    s = rep.surface
    print(f"medoid    {rep.names[s.medoid_index]}")
    print(f"surface   pooled SD {s.pooled_sd_mm:.3f} mm, MDC95 {s.mdc_mm:.3f} mm, per-vertex SD median "
          f"{s.to_json()['per_vertex_sd_mm'].get('median', float('nan')):.3f} mm")
    print("\n" + checks_table(evaluate(rep.figures(), REPEAT_THRESHOLDS)))
    for w in rep.warnings:
        print(f"WARNING: {w}")
    write_json(out, rep.to_json())
    print(f"{args.repeats} repeats in {time.perf_counter() - t0:.0f} s -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
