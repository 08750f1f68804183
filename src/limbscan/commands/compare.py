"""``limbscan compare``: compare a mesh with a reference (clinical accuracy metrics)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec

log = logging.getLogger(__name__)


def add_roi_arguments(p: argparse.ArgumentParser) -> None:
    """--roi-length / --roi-height / --landmark / --axis / --slices (shared by the validation commands)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--roi-length", type=float, metavar="MM", help="ROI length from the distal end (mm)")
    g.add_argument(
        "--roi-height",
        type=float,
        metavar="MM",
        help="height of the ROI cut plane in the reference's axial frame (mm)",
    )
    g.add_argument(
        "--landmark",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="a landmark (reference coordinates, mm) the cut plane passes through",
    )
    p.add_argument(
        "--axis",
        choices=("base-normal", "principal"),
        default="base-normal",
        help="limb axis: base-normal (meshes in the marker frame, z up) or principal "
        "(meshes without a base, e.g. CT); default base-normal",
    )
    p.add_argument("--slices", type=int, default=10, metavar="N", help="axial slices for perimeters (10)")


def roi_from_args(args: argparse.Namespace) -> RoiSpec:
    roi = RoiSpec(
        length_mm=args.roi_length,
        height_mm=args.roi_height,
        landmark_mm=tuple(args.landmark) if args.landmark else None,
    )
    roi.check("command line")
    if args.slices < 1:
        raise InputError(f"--slices must be at least 1, got {args.slices}")
    return roi


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "compare",
        parents=[common],
        help="compare a mesh with a reference (clinical accuracy metrics)",
        description="Align TEST onto REF (FPFH + RANSAC, then multi-scale point-to-plane ICP) and "
        "compute, inside the reference's ROI, MRE, RMSE, IQR, Hausdorff, MAE, VErel and "
        "perimeter errors at 10 axial slices, against the clinical thresholds.",
    )
    p.add_argument("test", type=Path, help="mesh to validate (STL/PLY/OBJ, mm)")
    p.add_argument("ref", type=Path, help="reference mesh (STL/PLY/OBJ, mm)")
    p.add_argument("--no-align", action="store_true", help="the meshes are already in one frame")
    add_roi_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="write every figure and pass flag to OUT")
    p.add_argument("--html", type=Path, metavar="OUT", help="write an HTML report with heat-maps to OUT")
    p.add_argument("--deviation", type=Path, metavar="OUT.ply",
                   help="write the aligned test mesh coloured by its signed deviation (blue inside, red "
                        "outside; the value in mm as the vertex property deviation_mm) to OUT.ply")
    p.add_argument(
        "--test-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="multiply TEST coordinates by F (e.g. 1000 for metres)",
    )
    p.add_argument(
        "--ref-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="multiply REF coordinates by F (e.g. 1000 for metres)",
    )
    p.add_argument(
        "--max-distance",
        type=float,
        default=10.0,
        metavar="MM",
        help="radial errors beyond this count as unmatched (10 mm)",
    )
    p.add_argument("--strict", action="store_true", help="exit with status 1 unless every threshold passes")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.fileio import write_json, write_text
    from limbscan.meshio import write_mesh
    from limbscan.validation.accuracy import CompareOptions, compare_files, deviation_mesh
    from limbscan.validation.report import compare_html, compare_summary

    if args.deviation is not None and args.deviation.suffix.lower() != ".ply":
        raise InputError(f"--deviation {args.deviation}: the deviation map is written as PLY",
                         "give a file name ending in .ply")
    options = CompareOptions(
        align=not args.no_align,
        roi=roi_from_args(args),
        axis=args.axis,
        n_slices=args.slices,
        max_distance_mm=args.max_distance,
    )
    comp = compare_files(args.test, args.ref, options, args.test_scale, args.ref_scale)
    print(compare_summary(comp))
    if args.json:
        write_json(args.json, comp.to_json())
        log.info("wrote %s", args.json)
    if args.html:
        write_text(args.html, compare_html(comp))
        log.info("wrote %s", args.html)
    if args.deviation:
        write_mesh(deviation_mesh(comp), args.deviation)
        log.info("wrote %s", args.deviation)
    return 1 if args.strict and not comp.passed else 0
