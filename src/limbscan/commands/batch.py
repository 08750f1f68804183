"""``limbscan batch``: run many scans (process pool or Dask cluster)."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("batch", parents=[common], help="run many scans (process pool or Dask cluster)",
                       description="run many scans (process pool or Dask cluster)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan batch' is not implemented yet")
