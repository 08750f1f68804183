"""``limbscan measure``: ROI volume, surface area and axial perimeters of any mesh."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from limbscan.errors import InputError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "measure", parents=[common], help="measure ROI volume and perimeters of a mesh",
        description="Measure a limb mesh (STL/PLY/OBJ, millimetres) the way the pipeline "
                    "does: the ROI from the distal end to a cut plane perpendicular to the "
                    "limb axis, closed by a planar cap; its volume, surface area and length, "
                    "and perimeter, area and widths of N axial slices at the centres of N "
                    "equal intervals of the ROI. Heights are z in the axial frame: above "
                    "the marker plane for --axis base-normal, above the proximal end for "
                    "--axis principal.")
    p.add_argument("mesh", type=Path, help="mesh file (STL, PLY or OBJ) in millimetres")
    roi = p.add_mutually_exclusive_group()
    roi.add_argument("--roi-length", type=float, metavar="MM", default=None,
                     help="ROI length from the distal end")
    roi.add_argument("--roi-height", type=float, metavar="MM", default=None,
                     help="height of the cut plane (above the base for base-normal)")
    roi.add_argument("--landmark", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                     help="a landmark point (mm, mesh coordinates) the cut plane passes "
                          "through, e.g. the mid-patellar tendon (TT) or BAR (TF)")
    p.add_argument("--axis", choices=("base-normal", "principal"), default="base-normal",
                   help="limb axis: the mesh's z axis (default; the mesh is taken to be in "
                        "the marker frame, z = 0 the base plane, so without an ROI option "
                        "everything above z = 0 is measured) or the principal axis of the "
                        "surface (CT or other meshes without a base; heights from the "
                        "proximal end)")
    p.add_argument("--slices", type=int, default=10, metavar="N",
                   help="number of axial slices (default 10)")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="write the measurements as JSON")
    p.add_argument("--csv", type=Path, default=None, metavar="OUT",
                   help="write the slices as CSV")
    p.add_argument("--roi-mesh", type=Path, default=None, metavar="OUT",
                   help="write the watertight ROI (axial frame) as STL/PLY/OBJ")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT",
                   help="write a PNG of the limb with its slice rings and the perimeters")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from limbscan.fileio import write_json, write_text
    from limbscan.inputs import RoiSpec
    from limbscan.measure.figures import measure_cut
    from limbscan.measure.plot import plot_measurements
    from limbscan.measure.roi import cut_roi_axial
    from limbscan.meshio import load_mesh, write_mesh

    if args.slices < 1:
        raise InputError(f"--slices must be at least 1, got {args.slices}")
    for name in ("roi_length", "roi_height"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got {v}")
    roi = RoiSpec(length_mm=args.roi_length, height_mm=args.roi_height,
                  landmark_mm=tuple(args.landmark) if args.landmark else None)
    mesh = load_mesh(args.mesh)
    cut = cut_roi_axial(mesh, roi, args.axis)
    m = measure_cut(cut, args.slices, args.axis)

    table = Table(title=f"{args.mesh.name}: ROI {m.roi_length_mm:.1f} mm "
                        f"(cut at {m.cut_height_mm:.1f} mm, distal end {m.distal_height_mm:.1f} "
                        f"mm), volume {m.volume_ml:.2f} mL, surface {m.surface_area_cm2:.1f} cm²")
    for col in ("slice", "height mm", "perimeter mm", "area mm²", "ML mm", "AP mm"):
        table.add_column(col, justify="right")
    for i, s in enumerate(m.slices, 1):
        table.add_row(str(i), f"{s.height_mm:.1f}", f"{s.perimeter_mm:.2f}", f"{s.area_mm2:.1f}",
                      f"{s.width_ml_mm:.2f}", f"{s.width_ap_mm:.2f}")
    Console(file=sys.stdout, width=100).print(table)
    if args.json:
        doc = m.to_json()
        doc["source_mesh"] = str(args.mesh)
        write_json(args.json, doc)
    if args.csv:
        write_text(args.csv, m.to_csv())
    if args.roi_mesh:
        write_mesh(cut.mesh, args.roi_mesh)
    if args.plot:
        limb = mesh.copy()
        limb.apply_transform(cut.frame)
        plot_measurements(limb, m, args.plot, title=args.mesh.name)
    return 0
