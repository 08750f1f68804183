#!/usr/bin/env python3
"""Repeatability benchmark: N synthetic repeats of one phantom through the whole pipeline.

Renders ``limbscan synth --phantom P --preset PRESET --seed S`` for seeds 0..N-1 (each
seed a different camera path, blur, exposure and noise of the same limb; cached in
``<out>/cache/``), runs ``limbscan run`` on each (work folders in ``<out>/work/``) and
then ``limbscan repeatability`` on the N result meshes with the ground truth as the
reference (they share the marker frame, so ``--no-align``) inside the scan's ROI.
Writes ``<out>/repeatability_<phantom>.json`` (the command's figures).

    .venv/bin/python scripts/bench_repeatability.py --phantom tt-conical --repeats 5 --out bench
    .venv/bin/python scripts/bench_repeatability.py --preset video --duration 30 --out bench
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import yaml


def main() -> int:
    from limbscan.cli import main as cli

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=None,
                    help="video path length (s) passed to limbscan synth (default: the preset's)")
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    meshes: list[str] = []
    scans: list[Path] = []
    t0 = time.perf_counter()
    for seed in range(args.repeats):
        tag = f"{args.phantom}-{args.preset}" + (f"-{args.duration:g}s" if args.duration else "")
        scan = args.out / "cache" / f"{tag}-{seed}"
        work = args.out / "work" / f"{tag}-{seed}"
        if not (scan / "ground_truth" / "limb.ply").is_file():
            code = cli(["synth", "--phantom", args.phantom, "--preset", args.preset,
                        "--seed", str(seed), "--out", str(scan),
                        *(["--duration", str(args.duration)] if args.duration else [])])
            if code != 0:
                print(f"synth seed {seed} failed ({code})", file=sys.stderr)
                return code
        code = cli(["run", str(scan), "--work", str(work), "--preset", args.preset])
        if code != 0:
            print(f"limbscan run on seed {seed} failed ({code})", file=sys.stderr)
            return code
        meshes.append(str(work / "result" / "limb.ply"))
        scans.append(scan)
    roi = yaml.safe_load((scans[0] / "scan.yaml").read_text()).get("roi") or {}
    roi_args: list[str] = []
    if roi.get("height_mm") is not None:
        roi_args = ["--roi-height", str(roi["height_mm"])]
    elif roi.get("length_mm") is not None:
        roi_args = ["--roi-length", str(roi["length_mm"])]
    out = args.out / f"repeatability_{args.phantom}.json"
    code = cli(["repeatability", *meshes, "--reference", str(scans[0] / "ground_truth" / "limb.ply"),
                "--no-align", *roi_args, "--json", str(out)])
    print(f"{args.repeats} repeats in {time.perf_counter() - t0:.0f} s -> {out}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
