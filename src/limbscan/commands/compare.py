"""``limbscan compare``: compare a mesh with a reference (clinical accuracy metrics)."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("compare", parents=[common],
                       help="compare a mesh with a reference (clinical accuracy metrics)",
                       description="compare a mesh with a reference (clinical accuracy metrics)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan compare' is not implemented yet")
