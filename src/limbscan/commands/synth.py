"""``limbscan synth``: render a synthetic scan with exact ground truth."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("synth", parents=[common], help="render a synthetic scan with exact ground truth",
                       description="render a synthetic scan with exact ground truth")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan synth' is not implemented yet")
