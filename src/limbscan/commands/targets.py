"""``limbscan targets``: print-ready marker sheet and calibration board."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("targets", parents=[common], help="print-ready marker sheet and calibration board",
                       description="print-ready marker sheet and calibration board")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan targets' is not implemented yet")
