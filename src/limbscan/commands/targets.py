"""``limbscan targets``: print-ready marker sheet and calibration board."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "targets", parents=[common], help="print-ready marker sheet and calibration board",
        description="Write a print-ready PDF or SVG at exact physical size: 'markers' is the sheet of "
                    "ArUco markers for the base (ids, a 50 mm check ruler), 'charuco' the calibration "
                    "board for 'limbscan calibrate'. Print at 100 %% and check the ruler.")
    p.add_argument("kind", choices=("markers", "charuco"), help="what to draw")
    p.add_argument("--out", type=Path, required=True, help="output file, .pdf or .svg")
    p.add_argument("--page", default="A4", help="A4, A3, letter or WIDTHxHEIGHT in mm (default A4)")
    p.add_argument("--dictionary", default=None,
                   help="ArUco dictionary (default DICT_4X4_50 for markers, DICT_5X5_100 for charuco)")
    p.add_argument("--count", type=int, default=32, help="markers: number of markers (default 32)")
    p.add_argument("--first-id", type=int, default=0, help="markers: first id (default 0)")
    p.add_argument("--size-mm", type=float, default=20.0,
                   help="markers: black square side in mm (default 20)")
    p.add_argument("--squares", default="9x6", help="charuco: squares across x down (default 9x6)")
    p.add_argument("--square-mm", type=float, default=28.0, help="charuco: square side in mm (default 28)")
    p.add_argument("--marker-mm", type=float, default=20.0, help="charuco: marker side in mm (default 20)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.commands.calibrate import parse_squares
    from limbscan.targets import CharucoSpec, charuco_sheet, marker_sheet, parse_page, write_drawing

    if args.kind == "markers":
        page = parse_page(args.page)
        drawing = marker_sheet(args.dictionary or "DICT_4X4_50", args.count, args.size_mm,
                               args.first_id, page)
        what = f"{args.count} markers of {args.size_mm:g} mm"
    else:
        sx, sy = parse_squares(args.squares)
        spec = CharucoSpec(sx, sy, args.square_mm, args.marker_mm, args.dictionary or "DICT_5X5_100")
        drawing = charuco_sheet(spec, parse_page(args.page, landscape=True))
        what = f"ChArUco board ({spec.describe()})"
    write_drawing(drawing, args.out)
    print(f"wrote {args.out}: {what} on a {drawing.width_mm:g}x{drawing.height_mm:g} mm page; print at 100 % "
          "and check that the ruler measures 50 mm")
    return 0
