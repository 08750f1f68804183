"""``limbscan check``: acquisition QA of a scan folder before the full run."""

from __future__ import annotations

import argparse
from pathlib import Path

from limbscan.config import PRESETS

RETAKE_EXIT = 10
"""Exit code of a capture judged RETAKE (0: OK; errors keep their own codes, 2-7)."""


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "check", parents=[common], help="judge a capture before the run (OK or RETAKE)",
        description="Acquisition QA in seconds, before the full run: decodes the video once "
                    "at the dense stage's size (or reads the photos reduced), poses a "
                    "subsample from the markers and reports the coverage of view directions "
                    "around the base (azimuth x elevation), blur and exposure over time, "
                    "marker visibility and the distance range. Prints a verdict, OK or "
                    f"RETAKE, with advice. Exit code 0 for OK, {RETAKE_EXIT} for RETAKE, 2 for "
                    "bad input. The limits come from the config the run would use "
                    "(dense.pair_angle_max_deg, sfm.min_registered_fraction, "
                    "frames.window_min_ratio, ...): see docs/check.md.")
    p.add_argument("folder", type=Path, help="scan folder: a video or photos, camera.yaml, "
                                             "optional scan.yaml (never modified)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="write the whole section (figures, verdict, advice, per-frame series) "
                        "as JSON")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT",
                   help="write the coverage picture (PNG)")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="config preset whose limits apply (default: scan.yaml's preset, "
                        "else video or photo by the input)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="YAML file of config overrides, laid over the preset and scan.yaml")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.check import RETAKE, check_scan, summary_lines
    from limbscan.check.plot import plot_check
    from limbscan.errors import InputError
    from limbscan.fileio import write_bytes, write_json
    from limbscan.pipeline import prepare

    for out in (args.json, args.plot):
        if out is not None and out.is_dir():
            raise InputError(f"{out} is a folder", "give a file path, e.g. check.json or check.png")
    scan_input, config, preset = prepare(args.folder, args.preset, args.config)
    section = check_scan(scan_input, config)
    section["preset"] = preset
    if args.json:
        write_json(args.json, section)
    if args.plot:
        write_bytes(args.plot, plot_check(section))
    print(f"limbscan check {args.folder} ({section['source']['media']}, preset {preset}, "
          f"{section['seconds']:.1f} s)")
    for line in summary_lines(section):
        print(f"  {line}")
    return RETAKE_EXIT if section["verdict"] == RETAKE else 0
