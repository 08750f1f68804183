"""``limbscan repeatability``: repeatability of repeated scans of one limb."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from limbscan.commands.compare import add_roi_arguments, roi_from_args
from limbscan.errors import InputError

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "repeatability",
        parents=[common],
        help="repeatability of repeated scans of one limb",
        description="Medoid of N repeated scans, signed distances from it to every repeat, per-vertex "
        "SD/IQR/P95, pooled SD and MDC95 = 1.96*sqrt(2)*SD; volume and perimeter bias (with "
        "--reference) and MDC in %%.",
    )
    p.add_argument("meshes", type=Path, nargs="+", metavar="MESH", help="repeated scans (at least 3)")
    p.add_argument(
        "--reference",
        type=Path,
        metavar="REF",
        help="reference mesh of the limb: gives volume and perimeter bias",
    )
    p.add_argument("--no-align", action="store_true", help="the meshes are already in one frame")
    add_roi_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="write the figures to OUT")
    p.add_argument("--png", type=Path, metavar="OUT", help="write the per-vertex SD colour map to OUT")
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        metavar="F",
        help="multiply every mesh's coordinates by F (e.g. 1000 for metres)",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.fileio import write_bytes, write_json
    from limbscan.validation.accuracy import CompareOptions
    from limbscan.validation.meshes import check_units, load_mesh
    from limbscan.validation.render import render_views
    from limbscan.validation.repeatability import repeatability
    from limbscan.validation.report import checks_table
    from limbscan.validation.thresholds import REPEAT_THRESHOLDS, evaluate

    if len(args.meshes) < 3:
        raise InputError(
            f"repeatability needs at least 3 meshes, got {len(args.meshes)}",
            "give all repeated scans of one limb",
        )
    options = CompareOptions(
        align=not args.no_align, roi=roi_from_args(args), axis=args.axis, n_slices=args.slices
    )
    meshes = [load_mesh(p, f"MESH {i + 1}", args.scale) for i, p in enumerate(args.meshes)]
    for i, m in enumerate(meshes[1:], 2):
        check_units(m, meshes[0], str(args.meshes[i - 1]), str(args.meshes[0]), None)
    ref = load_mesh(args.reference, "REF", args.scale) if args.reference else None
    if ref is not None:
        check_units(meshes[0], ref, str(args.meshes[0]), str(args.reference), None)
    rep = repeatability(
        meshes, [str(p) for p in args.meshes], ref, str(args.reference) if args.reference else None, options
    )
    s = rep.surface
    print(f"medoid    {rep.names[s.medoid_index]}")
    print(
        f"surface   pooled SD {s.pooled_sd_mm:.3f} mm, MDC95 {s.mdc_mm:.3f} mm, per-vertex SD median "
        f"{rep.surface.to_json()['per_vertex_sd_mm'].get('median', float('nan')):.3f} mm"
    )
    print("\n" + checks_table(evaluate(rep.figures(), REPEAT_THRESHOLDS)))
    for w in rep.warnings:
        print(f"WARNING: {w}")
    if args.json:
        write_json(args.json, rep.to_json())
        log.info("wrote %s", args.json)
    if args.png:
        import numpy as np

        sd = s.per_vertex_sd_mm
        vmax = float(np.nanpercentile(sd, 99)) if np.isfinite(sd).any() else 1.0
        from limbscan.measure import frame as measurement

        png = render_views(
            rep.medoid,
            sd,
            measurement.limb_frame(rep.medoid, args.axis),
            f"per-vertex SD over {len(meshes) - 1} repeats (medoid: {Path(rep.names[s.medoid_index]).name})",
            "SD (mm)",
            cmap="viridis",
            vmin=0.0,
            vmax=max(vmax, 1e-6),
        )
        write_bytes(args.png, png)
        log.info("wrote %s", args.png)
    return 0
