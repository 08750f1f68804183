"""``limbscan run``: the whole pipeline on one scan folder."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from limbscan.config import PRESETS, PipelineConfig, build_config
from limbscan.inputs import ScanInput, inspect_folder, load_scan_info
from limbscan.logs import add_file_log, remove_file_log
from limbscan.runner import STAGE_NAMES, StageOutcome, run_pipeline
from limbscan.scanfolder import ScanFolder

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


def prepare(folder: Path, preset: str | None = None, config_file: Path | None = None
            ) -> tuple[ScanInput, PipelineConfig, str]:
    """Check the scan folder and build its configuration."""
    scan_yaml = folder / "scan.yaml"
    info = load_scan_info(scan_yaml if scan_yaml.is_file() else None)
    # The input kind decides the default preset; allow_mixed is only known after the config.
    probe = inspect_folder(folder, allow_mixed=True)
    chosen = preset or info.preset or ("video" if probe.kind == "video" else "photo")
    config = build_config(chosen, info.config, str(scan_yaml), config_file)
    scan_input = inspect_folder(folder, allow_mixed=config.frames.allow_mixed)
    return scan_input, config, chosen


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
    scan_input, config, preset = prepare(args.folder, args.preset, args.config)
    scan = ScanFolder(args.folder, args.work)
    scan.create()
    add_file_log(scan.log_file)
    try:
        log.info("scan %s (%s, %d file(s)), preset %s, work folder %s", scan.input_dir,
                 scan_input.kind, len(scan_input.media), preset, scan.work_dir)
        try:
            outcomes = run_pipeline(scan, config, scan_input, from_stage=args.from_stage,
                                    to_stage=args.to_stage, only=args.only, force=args.force)
        finally:
            _report(scan, scan_input, preset)
        print_summary(outcomes)
        log.info("report: %s", scan.report_html)
    finally:
        remove_file_log()
    return 0


def _report(scan: ScanFolder, scan_input: ScanInput, preset: str) -> None:
    """Write the HTML report of whatever has been produced (also after a failure)."""
    from limbscan.report import write_report

    try:
        write_report(scan, scan_input, preset)
    except Exception as exc:  # the report must never hide the run's own outcome
        log.warning("could not write the report: %s", exc)
