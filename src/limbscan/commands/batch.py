"""``limbscan batch``: many scans with a local process pool or a Dask cluster."""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

from limbscan.batch import (
    ScanJob,
    ScanResult,
    collect_measurements,
    discover_scans,
    run_dask,
    run_local,
    work_folders,
    write_results,
)
from limbscan.config import PRESETS
from limbscan.errors import InputError
from limbscan.runner import STAGE_NAMES

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("batch", parents=[common], help="run many scans (process pool or Dask cluster)",
                       description="Run the pipeline on every scan folder under a directory (any "
                                   "folder with a camera.yaml) or listed in a file. Up-to-date "
                                   "scans are skipped; a failed scan never stops the others; the "
                                   "exit code is non-zero when any scan failed.")
    p.add_argument("source", type=Path, metavar="LIST_OR_DIR",
                   help="folder of scan folders, or a text/CSV file listing them")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="scans processed at once on this machine (default 1)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="submit the jobs to this Dask distributed scheduler instead")
    p.add_argument("--work-root", type=Path, default=None, metavar="DIR",
                   help="put each scan's work folder in DIR/<scan name> (default: next to each scan)")
    p.add_argument("--preset", choices=PRESETS, default=None, help="config preset for every scan")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="YAML config overrides for every scan")
    p.add_argument("--from", dest="from_stage", choices=STAGE_NAMES, default=None, metavar="STAGE",
                   help="re-run from this stage")
    p.add_argument("--to", dest="to_stage", choices=STAGE_NAMES, default=None, metavar="STAGE",
                   help="stop after this stage")
    p.add_argument("--force", action="store_true", help="re-run stages even when up to date")
    p.add_argument("--threads", type=int, default=0, metavar="N",
                   help="threads per job (default: cores / jobs)")
    p.add_argument("--results", type=Path, default=Path("batch_results.csv"), metavar="CSV",
                   help="results table (default batch_results.csv); 'limbscan study' reads it")
    p.add_argument("--collect", type=Path, default=None, metavar="CSV",
                   help="also collect every scan's measurements (one row per slice) into CSV")
    p.set_defaults(func=main)


def print_table(results: list[ScanResult]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="limbscan batch")
    for col in ("scan", "status", "time (s)", "volume (mL)", "error"):
        table.add_column(col, justify="right" if col in ("time (s)", "volume (mL)") else "left")
    for r in results:
        vol = f"{r.volume_ml:.1f}" if r.volume_ml is not None else ""
        table.add_row(r.scan, r.status, f"{r.seconds:.1f}", vol, r.error)
    Console(stderr=True).print(table)


def main(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}",
                         "give the number of scans to process at once, e.g. --jobs 2")
    if args.threads < 0:
        raise InputError(f"--threads must be 0 (automatic) or more, got {args.threads}")
    folders = discover_scans(args.source)
    cores = os.cpu_count() or 1
    n_jobs = args.jobs
    threads = args.threads if args.threads > 0 else max(1, cores // n_jobs)
    jobs = [ScanJob(folder=str(f), work=str(w), preset=args.preset,
                    config_file=str(args.config.resolve()) if args.config else None,
                    from_stage=args.from_stage, to_stage=args.to_stage, force=args.force,
                    threads=threads) for f, w in zip(folders, work_folders(folders, args.work_root),
                                                     strict=True)]
    log.info("%d scan(s), %s", len(jobs),
             f"Dask scheduler {args.scheduler}" if args.scheduler else
             f"{n_jobs} local job(s) x {threads} thread(s)")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("batch"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), transient=True) as progress:
        task = progress.add_task("", total=len(jobs))

        def done(r: ScanResult) -> None:
            progress.update(task, advance=1, description=f"{r.scan}: {r.status}")
            log.info("%s: %s (%.1f s)%s", r.scan, r.status, r.seconds,
                     f" -- {r.error}" if r.error else "")

        if args.scheduler:
            results = run_dask(jobs, args.scheduler, done)
        else:
            results = run_local(jobs, n_jobs, done)
    write_results(results, args.results)
    if args.collect:
        n = collect_measurements(folders, args.work_root, args.collect)
        log.info("collected %d measurement rows into %s", n, args.collect)
    print_table(results)
    failed = [r for r in results if r.status == "failed"]
    log.info("%d ok, %d failed; results in %s", len(results) - len(failed), len(failed), args.results)
    return 1 if failed else 0
