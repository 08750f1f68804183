"""``limbscan run``: the whole pipeline on one scan folder."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from limbscan.config import PRESETS
from limbscan.pipeline import run_scan
from limbscan.runner import STAGE_NAMES, StageOutcome

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("run", parents=[common], help="run the pipeline on a scan folder",
                       description="Run the pipeline (frames, masks, markers, sfm, dense, "
                                   "smooth, measure) on a scan folder. Finished stages are "
                                   "skipped unless their config or inputs changed.")
    p.add_argument("folder", type=Path, help="scan folder: a video or photos, camera.yaml, "
                                             "optional scan.yaml (never modified)")
    p.add_argument("--work", type=Path, default=None, metavar="DIR",
                   help="work folder (default: <folder>.limbscan next to the scan folder)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="YAML file of config overrides, laid over the preset and scan.yaml")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="config preset (default: scan.yaml's preset, else video or photo "
                        "by the input)")
    p.add_argument("--from", dest="from_stage", choices=STAGE_NAMES, default=None,
                   metavar="STAGE", help="first stage to run (earlier ones must be done)")
    p.add_argument("--to", dest="to_stage", choices=STAGE_NAMES, default=None,
                   metavar="STAGE", help="last stage to run")
    p.add_argument("--only", choices=STAGE_NAMES, default=None, metavar="STAGE",
                   help="run just this stage")
    p.add_argument("--force", action="store_true",
                   help="re-run the selected stages even when they are up to date")
    p.set_defaults(func=main)


def print_summary(outcomes: Sequence[StageOutcome]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="limbscan run")
    for col in ("stage", "status", "time (s)", "peak MB", "note"):
        table.add_column(col, justify="right" if col in ("time (s)", "peak MB") else "left")
    for o in outcomes:
        note = o.error or ", ".join(f"{k}={v}" for k, v in list(o.summary.items())[:3])
        table.add_row(o.name, o.status, f"{o.seconds:.1f}", f"{o.peak_mb:.0f}", note)
    Console(stderr=True).print(table)


def main(args: argparse.Namespace) -> int:
    result = run_scan(args.folder, args.work, args.preset, args.config, from_=args.from_stage,
                      to=args.to_stage, only=args.only, force=args.force)
    print_summary(result.outcomes)
    return 0
