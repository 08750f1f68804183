"""``limbscan track``: follow one limb over a series of scans."""

from __future__ import annotations

import argparse
import csv
import io
import logging
import math
from pathlib import Path
from typing import Any

from limbscan.errors import InputError

log = logging.getLogger(__name__)

EXAMPLE = """examples:
  limbscan track visit1.limbscan@2026-01-05,doff=10,ply=3 visit2.limbscan@2026-02-02,doff=10,ply=2 \\
                 visit3.limbscan@2026-03-02T09:30,doff=12,ply=2 --out trend/
  limbscan track jan.stl@2026-01-05 feb.stl@2026-02-02 --axis principal --roi-length 150 --out t/

Each SCAN is PATH@DATE[,doff=MIN][,ply=N][,label=TEXT]: PATH is a work folder (scan.limbscan/),
a scan folder whose default work folder has been run, or an STL/PLY/OBJ mesh in mm; DATE is
YYYY-MM-DD or YYYY-MM-DDTHH:MM; doff = minutes since the socket came off; ply = sock ply worn.
Writes DIR/track.html, track.csv (one row per scan), track.json, trend.png and change_maps/."""


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "track", parents=[common],
        help="follow one limb over a series of scans (volume, perimeters, change maps)",
        description="Align a series of scans of one limb onto the first (or --reference) on the "
        "stable proximal band, measure every scan on the reference's planes (ROI volume, "
        "perimeters and ML/AP widths at fixed levels), and give the change from the previous "
        "scan and the reference with a verdict against the minimal detectable change, in % and "
        "in sock plies, and a signed change map per scan.",
        epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scans", nargs="+", metavar="SCAN@DATE", help="two or more scans (see below)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--reference", type=int, default=1, metavar="K",
                   help="the K-th scan in date order is the reference (default 1, the earliest)")
    p.add_argument("--align", choices=("plane", "full", "none"), default=None,
                   help="plane: shift in x, y and rotation about z on the proximal band (default for "
                   "base-normal: the marker plane fixes z and tilt); full: six degrees of freedom on "
                   "the band (default for principal); none: the meshes share one frame")
    p.add_argument("--no-align", action="store_true", help="the same as --align none")
    roi = p.add_mutually_exclusive_group()
    roi.add_argument("--roi-length", type=float, metavar="MM", help="ROI length from the distal end")
    roi.add_argument("--roi-height", type=float, metavar="MM", help="height of the ROI cut plane")
    roi.add_argument("--landmark", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="a point (reference coordinates, mm) the cut plane passes through")
    p.add_argument("--axis", choices=("base-normal", "principal"), default="base-normal",
                   help="limb axis of the reference: base-normal (marker frame, z up; default) or "
                   "principal (meshes without a base)")
    p.add_argument("--levels", type=float, nargs="+", metavar="MM",
                   help="level distances from the reference's distal end (default: every ~1/5 of the ROI)")
    p.add_argument("--band", type=float, default=0.3, metavar="F",
                   help="alignment band: the proximal part up to F of the ROI above the cut (0.3)")
    mdc = p.add_mutually_exclusive_group()
    mdc.add_argument("--mdc-percent", type=float, metavar="P",
                     help="minimal detectable change of volumes, perimeters and widths in %%")
    mdc.add_argument("--repeatability", type=Path, metavar="JSON",
                     help="take the MDCs from a 'limbscan repeatability --json' file")
    p.add_argument("--max-distance", type=float, default=10.0, metavar="MM",
                   help="change-map distances beyond this count as unmatched (10 mm)")
    p.add_argument("--scale", type=float, default=1.0, metavar="F",
                   help="multiply every mesh's coordinates by F (e.g. 1000 for metres)")
    p.set_defaults(func=main)


def _options(args: argparse.Namespace) -> Any:
    from limbscan.inputs import RoiSpec
    from limbscan.track.analysis import TrackOptions
    from limbscan.track.mdc import PROJECT_MDC, mdc_from_percent, mdc_from_repeatability

    roi = None
    if args.roi_length is not None or args.roi_height is not None or args.landmark is not None:
        roi = RoiSpec(length_mm=args.roi_length, height_mm=args.roi_height,
                      landmark_mm=tuple(args.landmark) if args.landmark else None)
        roi.check("command line")
    if not (math.isfinite(args.band) and 0.05 <= args.band <= 0.9):
        raise InputError(f"--band must be between 0.05 and 0.9, got {args.band}",
                         "give the fraction of the ROI, from the cut, to align on (e.g. 0.3)")
    if not (math.isfinite(args.max_distance) and args.max_distance > 0):
        raise InputError(f"--max-distance must be positive, got {args.max_distance}")
    if args.levels is not None and not all(math.isfinite(x) for x in args.levels):
        raise InputError("--levels must be numbers (mm from the distal end)")
    if args.mdc_percent is not None:
        mdc = mdc_from_percent(args.mdc_percent)
    elif args.repeatability is not None:
        mdc = mdc_from_repeatability(args.repeatability)
    else:
        mdc = PROJECT_MDC
    if args.no_align and args.align not in (None, "none"):
        raise InputError(f"--no-align contradicts --align {args.align}", "give one of them")
    levels = tuple(sorted(args.levels)) if args.levels else None
    return TrackOptions(align="none" if args.no_align else args.align, reference=args.reference - 1,
                        roi=roi, axis=args.axis, levels_mm=levels, band_fraction=args.band,
                        max_distance_mm=args.max_distance, mdc=mdc)


def csv_text(rows: list[dict[str, Any]]) -> str:
    """The rows as CSV (strings that a spreadsheet would take for a formula are quoted)."""
    from limbscan.batch import spreadsheet_cell

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if v is None else f"{v:.6g}" if isinstance(v, float) else spreadsheet_cell(v))
                         for k, v in r.items()})
    return buf.getvalue()


def _cell(c: Any) -> str:
    from limbscan.track.mdc import sock_ply

    if c is None or c.pct is None:
        return ""
    word = "CHANGE" if c.verdict == "change" else "within MDC"
    return f"{c.pct:+.2f} % {word} ({sock_ply(c.pct):+.1f} ply)"


def summary(track: Any) -> str:
    """The console table: one line per scan, the ROI volume and its changes."""
    lines = [f"{'#':>2}  {'date':<16} {'scan':<24} {'ROI mL':>9}  {'vs previous':<32} vs reference"]
    for i, r in enumerate(track.results):
        vol = r.figures.get("roi_volume_ml")
        ref = "(reference)" if i == track.reference_index else _cell(r.vs_reference.get("roi_volume_ml"))
        lines.append(f"{i + 1:>2}  {r.scan.spec.date_text:<16} {r.scan.label[:24]:<24} "
                     f"{'' if vol is None else f'{vol:.2f}':>9}  "
                     f"{_cell(r.vs_previous.get('roi_volume_ml')):<32} {ref}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from limbscan.fileio import write_text
    from limbscan.track.analysis import summary_rows, track_series
    from limbscan.track.outputs import TrackFolder, change_viewers_html, write_outputs
    from limbscan.track.page import track_html
    from limbscan.track.series import load_series

    options = _options(args)
    scans = load_series(list(args.scans), args.scale)
    track = track_series(scans, options)
    folder = TrackFolder(args.out)
    pictures = write_outputs(track, folder)
    write_text(folder.csv, csv_text(summary_rows(track)))
    write_text(folder.html, track_html(track, pictures, viewer_html=change_viewers_html(track)))
    print(summary(track))
    for w in track.warnings:
        print(f"WARNING: {w}")
    print(f"wrote {folder.html}")
    return 0
