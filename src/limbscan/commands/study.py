"""``limbscan study``: accuracy, repeatability and ANOVA over a study table."""

from __future__ import annotations

import argparse

from limbscan.errors import LimbscanError


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("study", parents=[common], help="accuracy, repeatability and ANOVA over a study table",
                       description="accuracy, repeatability and ANOVA over a study table")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raise LimbscanError("'limbscan study' is not implemented yet")
