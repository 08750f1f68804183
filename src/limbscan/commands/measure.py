"""``limbscan measure``: measure ROI volume and perimeters of a mesh."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("measure", parents=[common], help="measure ROI volume and perimeters of a mesh",
                       description="measure ROI volume and perimeters of a mesh")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan measure' is not implemented yet")
