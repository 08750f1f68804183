"""``limbscan repeatability``: repeatability of repeated scans of one limb."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("repeatability", parents=[common], help="repeatability of repeated scans of one limb",
                       description="repeatability of repeated scans of one limb")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan repeatability' is not implemented yet")
