"""``limbscan calibrate``: calibrate a camera from ChArUco/checkerboard views."""

from __future__ import annotations

import argparse
from pathlib import Path

from limbscan.errors import InputError


def parse_squares(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise InputError(f"--squares {text}: expected COLSxROWS, e.g. 9x6") from exc
    return x, y


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "calibrate", parents=[common], help="calibrate a camera from ChArUco/checkerboard views",
        description="Calibrate a camera from photos or a video of a ChArUco board (preferred; print one "
                    "with 'limbscan targets charuco') or a checkerboard, and write camera.yaml. Use the "
                    "same camera, zoom, focus and resolution as for the scans.")
    p.add_argument("source", type=Path, help="folder of board photos, or a video of the board")
    p.add_argument("--out", type=Path, default=Path("camera.yaml"), help="camera.yaml to write "
                   "(default: ./camera.yaml)")
    p.add_argument("--board", choices=("charuco", "checkerboard"), default="charuco", help="board type")
    p.add_argument("--squares", default="9x6", help="squares across x down (default 9x6)")
    p.add_argument("--square-mm", type=float, default=28.0, help="side of one square in mm (default 28)")
    p.add_argument("--marker-mm", type=float, default=20.0, help="ChArUco marker side in mm (default 20)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco marker dictionary")
    p.add_argument("--model", choices=("OPENCV", "PINHOLE"), default="OPENCV",
                   help="OPENCV estimates k1 k2 p1 p2 (and k3 with --k3); PINHOLE no distortion")
    p.add_argument("--k3", action="store_true", help="also estimate k3 (wide-angle lenses)")
    p.add_argument("--min-views", type=int, default=10, help="fewer usable views is an error")
    p.add_argument("--min-corners", type=int, default=12,
                   help="a view needs at least this many identified board corners; any part of the "
                        "board may show (default 12)")
    p.add_argument("--max-views", type=int, default=60, help="use at most this many views (spread evenly)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.calibration import BoardSpec, calibrate, write_camera_yaml

    if args.min_corners < 4:
        raise InputError(f"--min-corners {args.min_corners}: a view needs at least 4 corners",
                         "give --min-corners 4 or more (default 12)")
    sx, sy = parse_squares(args.squares)
    spec = BoardSpec(args.board, sx, sy, args.square_mm, args.marker_mm, args.dictionary)
    result = calibrate(args.source, spec, args.model, fix_k3=not args.k3, min_views=args.min_views,
                       max_views=args.max_views, min_corners=args.min_corners)
    write_camera_yaml(args.out, result, spec, args.source)
    cam = result.camera
    print(f"views used: {len(result.per_view_px)}, rejected: {len(result.rejected)}")
    for name, err in sorted(result.per_view_px.items()):
        print(f"  {name:32s} {err:7.3f} px")
    for name, reason in sorted(result.rejected.items()):
        print(f"  {name:32s} rejected: {reason}")
    print(f"RMS reprojection error: {result.rms_px:.3f} px; "
          f"coverage {100 * result.coverage:.0f} % of the image")
    print(f"fx {cam.fx:.2f}  fy {cam.fy:.2f}  cx {cam.cx:.2f}  cy {cam.cy:.2f}  "
          f"k1 {cam.k1:.5f}  k2 {cam.k2:.5f}  p1 {cam.p1:.5f}  p2 {cam.p2:.5f}  k3 {cam.k3:.5f}")
    print(f"wrote {args.out}")
    return 0
