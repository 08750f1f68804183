"""``limbscan study``: accuracy, repeatability and ANOVA over a study table."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from limbscan.commands.compare import add_roi_arguments, roi_from_args
from limbscan.errors import InputError

log = logging.getLogger(__name__)

EPILOG = """\
table columns (CSV header or YAML keys; case-insensitive, spaces = underscores):
  mesh        mesh path, relative to the table (aliases: mesh_path, path, mesh_file)
  limb_model  limb model, the ANOVA factor (aliases: limb, model)
  modality    acquisition modality; rows with modality 'reference' give a model's reference
  repeat      repeat number (alias: rep)
  scan        optional scan id (default: mesh file name)
  reference   optional reference mesh of the row's limb model
  status      optional; rows not 'ok'/'up to date' are skipped (limbscan batch results)
A 'limbscan batch' results.csv works as is with --reference MODEL=PATH.
YAML: {scans: [{mesh:, limb_model:, modality:, repeat:}, ...], references: {MODEL: PATH}}
"""


def _reference(text: str) -> tuple[str, Path]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected MODEL=PATH, got '{text}'")
    model, path = text.split("=", 1)
    return model.strip(), Path(path)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "study",
        parents=[common],
        help="accuracy, repeatability and ANOVA over a study table",
        description="Compare every scan of a study table with its limb model's reference, compute bias and "
        "MDC of volume and perimeter and the surface repeatability per (modality, limb model), "
        "and a one-way ANOVA of VErel and perimeter error by limb model per modality; writes "
        "paper-like tables (CSV + markdown) and box plots.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("table", type=Path, help="study table (CSV or YAML)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--reference",
        type=_reference,
        action="append",
        default=[],
        metavar="MODEL=PATH",
        help="reference mesh of a limb model (repeatable)",
    )
    p.add_argument("--no-align", action="store_true", help="the scans are already in their reference's frame")
    add_roi_arguments(p)
    p.add_argument(
        "--max-distance",
        type=float,
        default=10.0,
        metavar="MM",
        help="radial errors beyond this count as unmatched (10 mm)",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from limbscan.validation.accuracy import CompareOptions
    from limbscan.validation.study import load_table, run_study

    if args.out.exists() and not args.out.is_dir():
        raise InputError(f"--out {args.out} is a file", "give a folder")
    table = load_table(args.table, dict(args.reference))
    options = CompareOptions(
        align=not args.no_align,
        roi=roi_from_args(args),
        axis=args.axis,
        n_slices=args.slices,
        max_distance_mm=args.max_distance,
    )
    summary = run_study(table, args.out, options)
    print(
        f"compared {len(summary['scans'])} scan(s) in {len(summary['groups'])} group(s); "
        f"tables and plots in {args.out}"
    )
    print((args.out / "anova.md").read_text(encoding="utf-8"))
    for w in summary["warnings"]:
        print(f"WARNING: {w}")
    return 0
