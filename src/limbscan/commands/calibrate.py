"""``limbscan calibrate``: calibrate a camera from ChArUco/checkerboard views."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("calibrate", parents=[common],
                       help="calibrate a camera from ChArUco/checkerboard views",
                       description="calibrate a camera from ChArUco/checkerboard views")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan calibrate' is not implemented yet")
