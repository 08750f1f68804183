"""``limbscan demo``: render a small synthetic scan, run the pipeline, check it against the truth.

This is the README's main job on a fresh machine: it needs no data of yours.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("demo", parents=[common],
                       help="synthetic scan -> pipeline -> measurements and accuracy vs truth",
                       description="Render a small synthetic scan with exact ground truth "
                                   "(limbscan synth), run the whole pipeline on it (limbscan run), "
                                   "then print the measurements and the accuracy against the "
                                   "ground truth (limbscan compare).")
    p.add_argument("--phantom", default="tt-conical", help="phantom to render (default tt-conical)")
    p.add_argument("--preset", default="ci", help="synth and pipeline preset (default ci)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic scan")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="folder for the scan, its work folder and the comparison "
                        "(default: a folder under the system temp dir, reused between runs)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.commands.run import print_summary
    from limbscan.fileio import write_json
    from limbscan.inputs import InputFolder
    from limbscan.pipeline import compare_with_truth, run_scan
    from limbscan.synth import synthesize
    from limbscan.validation.report import compare_summary

    out = args.out or Path(tempfile.gettempdir()) / f"limbscan-demo-{args.phantom}-{args.preset}-{args.seed}"
    out = out.resolve()
    scan = out / "scan"
    if not InputFolder(scan).has_ground_truth():
        log.info("rendering synthetic scan %s (%s, seed %d) into %s", args.phantom, args.preset,
                 args.seed, scan)
        synthesize(args.phantom, scan, preset=args.preset, seed=args.seed)
    result = run_scan(scan, out / "work", args.preset)
    print_summary(result.outcomes)
    meas = result.measurements or {}
    print(f"\nROI volume {meas['volume_ml']:.1f} mL, ROI length {meas['roi_length_mm']:.1f} mm")
    for s in meas["slices"]:
        print(f"  height {s['height_mm']:7.1f} mm  perimeter {s['perimeter_mm']:7.1f} mm")
    comp = compare_with_truth(result)
    print(compare_summary(comp))
    report = out / "compare.json"
    write_json(report, comp.to_json())
    print(f"\naccuracy against the ground truth: {report}")
    print(f"HTML report of the run: {result.report_html}")
    return 0
