"""Batch re-processing of many scans: a local process pool or a Dask cluster.

Each scan is one job that runs the staged pipeline on its folder (stages stay
sequential within a scan); the stage hashes make a re-run skip scans that are up
to date. One failed scan never stops the others. Jobs get ``threads`` OpenMP
threads each so that N jobs do not oversubscribe the cores.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from limbscan.errors import InputError, LimbscanError
from limbscan.fileio import atomic_path
from limbscan.inputs import InputFolder, ScanInfo

log = logging.getLogger(__name__)

RESULT_COLUMNS = ("scan", "folder", "work", "status", "seconds", "volume_ml", "roi_length_mm",
                  "mesh", "measurements", "limb_model", "modality", "repeat", "error")


@dataclass
class ScanJob:
    """One scan to process (paths are absolute: on shared storage for a cluster)."""

    folder: str
    work: str
    preset: str | None = None
    config_file: str | None = None
    from_stage: str | None = None
    to_stage: str | None = None
    force: bool = False
    threads: int = 1


@dataclass
class ScanResult:
    scan: str
    folder: str
    work: str
    status: str                     # "ok", "up to date", "failed"
    seconds: float = 0.0
    volume_ml: float | None = None
    roi_length_mm: float | None = None
    mesh: str = ""
    measurements: str = ""
    limb_model: str = ""
    modality: str = ""
    repeat: int | None = None
    error: str = ""
    stages: dict[str, str] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("stages")
        return {k: ("" if d[k] is None else d[k]) for k in RESULT_COLUMNS}


def discover_scans(source: Path) -> list[Path]:
    """Scan folders under a directory (any folder holding camera.yaml), or listed in a file.

    A list file holds one folder per line (``#`` comments allowed; relative paths are
    relative to the file), or is a CSV with a ``folder`` or ``scan`` column.
    """
    source = Path(source)
    if not source.exists():
        raise InputError(f"{source} does not exist", "give a folder of scan folders or a list file")
    if source.is_dir():
        found = sorted({p.parent.resolve() for p in source.rglob(InputFolder.CAMERA)
                        if ".limbscan" not in str(p.parent)
                        and InputFolder.GROUND_TRUTH not in p.parts})
        if not found:
            raise InputError(f"no scan folders (with camera.yaml) under {source}",
                             "point at the folder that holds the scan folders")
        return found
    text = source.read_text(encoding="utf-8")
    base = source.parent
    folders: list[Path] = []
    if source.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        col = next((c for c in ("folder", "scan") if c in (reader.fieldnames or [])), None)
        if col is None:
            raise InputError(f"{source}: a CSV scan list needs a 'folder' or 'scan' column")
        folders = [Path(r[col]) for r in reader if r.get(col)]
    else:
        folders = [Path(line.strip()) for line in text.splitlines()
                   if line.strip() and not line.lstrip().startswith("#")]
    out = list(dict.fromkeys((p if p.is_absolute() else base / p).resolve() for p in folders))
    if not out:
        raise InputError(f"{source} lists no scan folders", "write one scan folder per line")
    return out


def work_folders(folders: Sequence[Path], work_root: Path | None) -> list[Path]:
    """One work folder per scan: beside it (``<scan>.limbscan``) or, with ``work_root``, under
    it at the scan's path relative to the scans' common folder, so that ``A/scan`` and
    ``B/scan`` never share one."""
    from limbscan.scanfolder import default_work_dir

    resolved = [Path(f).resolve() for f in folders]
    if work_root is None:
        out = [default_work_dir(f) for f in resolved]
    else:
        common = Path(os.path.commonpath(resolved)) if resolved else Path("/")
        if common in resolved:
            common = common.parent
        out = [(Path(work_root) / f.relative_to(common)).resolve() for f in resolved]
    seen: dict[Path, Path] = {}
    for folder, work in zip(resolved, out, strict=True):
        if work in seen:
            raise InputError(f"scans {seen[work]} and {folder} would share the work folder {work}",
                             "list each scan folder once")
        seen[work] = folder
    return out


def process_scan(job: ScanJob) -> ScanResult:
    """Run the pipeline on one scan; never raises for a scan's own failure."""
    os.environ["OMP_NUM_THREADS"] = str(job.threads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from limbscan.pipeline import run_scan

    folder = Path(job.folder)
    result = ScanResult(scan=folder.name, folder=str(folder), work=job.work, status="failed")
    start = time.perf_counter()
    try:
        run = run_scan(folder, job.work, job.preset, job.config_file, from_=job.from_stage,
                       to=job.to_stage, force=job.force)
        _describe(result, run.scan_input.info, run.scan_input.kind)
        result.stages = {o.name: o.status for o in run.outcomes}
        result.status = "up to date" if run.up_to_date else "ok"
        scan = run.folder
        meas = scan.result_file("measurements.json")
        data = run.measurements
        if data is not None:
            result.volume_ml = data.get("volume_ml")
            result.roi_length_mm = data.get("roi_length_mm")
            result.measurements = str(meas)
        mesh = scan.result_file("limb.ply")
        if mesh.is_file():
            result.mesh = str(mesh)
    except LimbscanError as exc:
        result.error = exc.one_line()
        _describe_failed(result, folder)
    except Exception as exc:  # a bug in one scan must not stop the batch
        result.error = f"internal error: {type(exc).__name__}: {exc}"
    result.seconds = round(time.perf_counter() - start, 2)
    return result


def _describe(result: ScanResult, info: ScanInfo, kind: str = "") -> None:
    """The study columns of a scan's row, from its scan.yaml."""
    result.limb_model = info.limb_model or info.subject
    result.modality = info.modality or kind
    result.repeat = info.repeat


def _describe_failed(result: ScanResult, folder: Path) -> None:
    """A failed scan's row keeps its study columns where its scan.yaml can be read."""
    try:
        _describe(result, InputFolder(folder).load_scan_info())
    except LimbscanError:
        return


def _pool_init() -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def run_local(jobs: Sequence[ScanJob], n_jobs: int,
              on_done: Callable[[ScanResult], None] | None = None) -> list[ScanResult]:
    """Run jobs in a local process pool of ``n_jobs`` workers (results in job order)."""
    results: dict[int, ScanResult] = {}
    if n_jobs <= 1:
        for i, job in enumerate(jobs):
            results[i] = process_scan(job)
            if on_done:
                on_done(results[i])
        return [results[i] for i in range(len(jobs))]
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx, initializer=_pool_init) as pool:
        pending: dict[Future[ScanResult], int] = {pool.submit(process_scan, j): i
                                                  for i, j in enumerate(jobs)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                try:
                    results[i] = fut.result()
                except Exception as exc:  # the worker process died
                    job = jobs[i]
                    results[i] = ScanResult(Path(job.folder).name, job.folder, job.work,
                                            "failed", error=f"worker died: {exc}")
                if on_done:
                    on_done(results[i])
    return [results[i] for i in range(len(jobs))]


def run_dask(jobs: Sequence[ScanJob], scheduler: str,
             on_done: Callable[[ScanResult], None] | None = None) -> list[ScanResult]:
    """Submit the same per-scan jobs to a Dask distributed scheduler."""
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        from limbscan.errors import MissingToolError

        raise MissingToolError("Dask distributed is not installed",
                               "pip install 'limbscan[batch]'") from exc
    try:
        client = Client(scheduler, timeout="20s")
    except OSError as exc:
        raise InputError(f"cannot reach the Dask scheduler at {scheduler}: {exc}",
                         "start it (dask scheduler / dask-jobqueue / dask-kubernetes) "
                         "or check the address") from exc
    try:
        futures = client.map(process_scan, list(jobs), pure=False,
                             key=[f"limbscan-{i}-{Path(j.folder).name}" for i, j in enumerate(jobs)])
        index = {f.key: i for i, f in enumerate(futures)}
        results: dict[int, ScanResult] = {}
        for fut in as_completed(futures):
            i = index[fut.key]
            try:
                results[i] = fut.result()
            except Exception as exc:
                job = jobs[i]
                results[i] = ScanResult(Path(job.folder).name, job.folder, job.work, "failed",
                                        error=f"worker failed: {exc}")
            if on_done:
                on_done(results[i])
        return [results[i] for i in range(len(jobs))]
    finally:
        client.close()


def spreadsheet_cell(value: Any) -> Any:
    """A CSV cell a spreadsheet shows as text: strings that would start a formula (``=``,
    ``+``, ``-``, ``@``, tab, carriage return) get a leading apostrophe; numbers stay."""
    if isinstance(value, str) and value[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + value
    return value


def write_results(results: Iterable[ScanResult], path: Path) -> None:
    """The batch results table (CSV) that ``limbscan study`` can read directly."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(RESULT_COLUMNS))
        writer.writeheader()
        for r in results:
            writer.writerow({k: spreadsheet_cell(v) for k, v in r.row().items()})


def collect_measurements(folders: Iterable[Path], work_root: Path | None, out: Path) -> int:
    """One CSV row per scan slice from every ``result/measurements.json``; returns rows written."""
    from limbscan.scanfolder import ScanFolder

    rows: list[dict[str, Any]] = []
    folders = list(folders)
    for folder, work in zip(folders, work_folders(folders, work_root), strict=True):
        data = ScanFolder(folder, work).load_measurements()
        if data is None:
            continue
        base = {"scan": spreadsheet_cell(folder.name), "volume_ml": data.get("volume_ml"),
                "surface_area_cm2": data.get("surface_area_cm2"),
                "roi_length_mm": data.get("roi_length_mm")}
        slices = data.get("slices") or [{}]
        for i, s in enumerate(slices):
            rows.append({**base, "slice": i, **{k: s.get(k) for k in
                         ("height_mm", "perimeter_mm", "area_mm2", "width_ml_mm", "width_ap_mm")}})
    cols = ["scan", "volume_ml", "surface_area_cm2", "roi_length_mm", "slice", "height_mm",
            "perimeter_mm", "area_mm2", "width_ml_mm", "width_ap_mm"]
    with atomic_path(out) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=cols)
        writer.writeheader()
        writer.writerows(rows)
    return len(rows)
