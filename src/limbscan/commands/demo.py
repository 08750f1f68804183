"""``limbscan demo``: render a small synthetic scan, run the pipeline, check it against the truth.

This is the README's main job on a fresh machine: it needs no data of yours.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import yaml

from limbscan.errors import LimbscanError, StageError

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
    from limbscan.cli import main as cli

    out = args.out or Path(tempfile.gettempdir()) / f"limbscan-demo-{args.phantom}-{args.preset}-{args.seed}"
    out = out.resolve()
    scan = out / "scan"
    work = out / "work"
    debug = ["--debug"] if getattr(args, "debug", False) else []
    if not (scan / "ground_truth" / "limb.ply").is_file():
        log.info("rendering synthetic scan %s (%s, seed %d) into %s", args.phantom, args.preset,
                 args.seed, scan)
        code = cli(["synth", "--phantom", args.phantom, "--preset", args.preset, "--seed",
                    str(args.seed), "--out", str(scan), *debug])
        if code != 0:
            return code
    code = cli(["run", str(scan), "--work", str(work), "--preset", args.preset, *debug])
    if code != 0:
        return code
    result = work / "result" / "limb.ply"
    if not result.is_file():
        raise StageError("measure", f"the run finished without {result}")
    meas = json.loads((work / "result" / "measurements.json").read_text())
    print(f"\nROI volume {meas['volume_ml']:.1f} mL, ROI length {meas['roi_length_mm']:.1f} mm")
    for s in meas["slices"]:
        print(f"  height {s['height_mm']:7.1f} mm  perimeter {s['perimeter_mm']:7.1f} mm")
    report = out / "compare.json"
    roi = yaml.safe_load((scan / "scan.yaml").read_text()).get("roi") or {}
    roi_args = ["--roi-height", str(roi["height_mm"])] if roi.get("height_mm") else []
    code = cli(["compare", str(result), str(scan / "ground_truth" / "limb.ply"), "--no-align",
                *roi_args, "--json", str(report), *debug])
    if not report.is_file():
        raise LimbscanError("the comparison with the ground truth produced no report")
    print(f"\naccuracy against the ground truth: {report}")
    print(f"HTML report of the run: {work / 'report' / 'report.html'}")
    return code
