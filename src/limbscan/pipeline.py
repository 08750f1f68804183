"""The library entry point: one scan folder through the staged pipeline.

``run_scan(folder)`` is what ``limbscan run``, ``limbscan batch``, ``limbscan demo``,
the tests and the benchmark scripts call (as hloc's ``main(conf, paths)``): it checks
the scan folder and builds its configuration (:func:`prepare`), runs the stages of
:data:`limbscan.runner.STAGES` with resume by hash, logs to the work folder's
``logs/limbscan.log`` and writes the HTML report of whatever was produced, also when
a stage fails (the error is then raised to the caller).

    from limbscan.pipeline import run_scan
    result = run_scan("path/to/scan", preset="ci")
    print(result.measurements["volume_ml"], result.report_html)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from limbscan.config import PipelineConfig, build_config, overlay
from limbscan.errors import InputError, StageError
from limbscan.fileio import read_json_dict
from limbscan.inputs import InputFolder, ScanInput
from limbscan.lock import WorkFolderLock
from limbscan.logs import add_file_log, remove_file_log
from limbscan.runner import StageOutcome, run_pipeline
from limbscan.scanfolder import ScanFolder

if TYPE_CHECKING:
    from limbscan.validation.accuracy import Comparison

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What one :func:`run_scan` did."""

    input_dir: Path
    work_dir: Path
    preset: str
    scan_input: ScanInput
    config: PipelineConfig
    outcomes: list[StageOutcome] = field(default_factory=list)

    @property
    def folder(self) -> ScanFolder:
        return ScanFolder(self.input_dir, self.work_dir)

    @property
    def report_html(self) -> Path:
        return self.folder.report_html

    @property
    def measurements(self) -> dict[str, Any] | None:
        """The published ``result/measurements.json`` (None until the measure stage ran)."""
        return read_json_dict(self.folder.result_file("measurements.json"))

    @property
    def up_to_date(self) -> bool:
        """Every selected stage was skipped (nothing had changed)."""
        return all(o.status == "skipped" for o in self.outcomes)


def prepare(folder: Path, preset: str | None = None, config_file: Path | None = None,
            overrides: Mapping[str, Any] | None = None) -> tuple[ScanInput, PipelineConfig, str]:
    """Check the scan folder and build its configuration.

    Defaults < preset (``preset``, else scan.yaml's ``preset``, else video or photo by the
    input) < scan.yaml ``config:`` < ``config_file`` < ``overrides`` (a mapping of the same
    keys, for library callers)."""
    inp = InputFolder(folder)
    inp.check_exists()
    info = inp.load_scan_info()
    # The input kind decides the default preset; allow_mixed is only known after the config.
    videos, _ = inp.media_files()
    chosen = preset or info.preset or ("video" if videos else "photo")
    config = build_config(chosen, info.config, str(inp.scan_yaml), config_file)
    if overrides:
        config = overlay(config, dict(overrides), "run_scan(overrides=...)")
    scan_input = inp.inspect(allow_mixed=config.frames.allow_mixed)
    return scan_input, config, chosen


def run_scan(
    folder: str | Path,
    work: str | Path | None = None,
    preset: str | None = None,
    config: str | Path | None = None,
    from_: str | None = None,
    to: str | None = None,
    only: str | None = None,
    force: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> RunResult:
    """Run the pipeline on one scan folder; raise :class:`~limbscan.errors.LimbscanError`
    when the input is bad or a stage fails (the report is written either way).

    ``work``: the work folder (default ``<folder>.limbscan`` beside the scan folder);
    ``config``: a YAML file of overrides; ``from_``/``to``/``only``: the stages to run
    (finished stages whose hash matches are skipped unless ``force``)."""
    folder = Path(folder)
    scan_input, cfg, chosen = prepare(folder, preset, Path(config) if config else None,
                                      overrides)
    scan = ScanFolder(folder, Path(work) if work else None)
    states: dict[str, str] = {}
    with WorkFolderLock(scan.work_dir):
        scan.create()
        add_file_log(scan.log_file)
        try:
            log.info("scan %s (%s, %d file(s)), preset %s, work folder %s", scan.input_dir,
                     scan_input.kind, len(scan_input.media), chosen, scan.work_dir)
            try:
                outcomes = run_pipeline(scan, cfg, scan_input, from_stage=from_, to_stage=to,
                                        only=only, force=force, states=states)
            finally:
                _report(scan, scan_input, chosen, states)
            log.info("report: %s", scan.report_html)
        finally:
            remove_file_log()
    return RunResult(scan.input_dir, scan.work_dir, chosen, scan_input, cfg, outcomes)


def _report(scan: ScanFolder, scan_input: ScanInput, preset: str, states: dict[str, str]
            ) -> None:
    """Write the HTML report of whatever is current (also after a failure)."""
    from limbscan.report import write_report

    try:
        write_report(scan, scan_input, preset, states)
    except Exception as exc:  # the report must never hide the run's own outcome
        log.warning("could not write the report: %s", exc)


def compare_with_truth(result: RunResult) -> Comparison:
    """The run's final mesh (``result/limb.ply``) against its scan's ground truth (a synthetic
    scan's ``ground_truth/limb.ply``), inside the scan's ROI, without alignment: both are in
    the marker frame, so the comparison includes the metric scale and pose."""
    from limbscan.validation.accuracy import CompareOptions, compare_files

    inp = InputFolder(result.input_dir)
    if not inp.has_ground_truth():
        raise InputError(f"{result.input_dir} has no ground truth ({inp.truth_mesh})",
                         "compare with the truth only on scans made by 'limbscan synth'")
    mesh = result.folder.result_file("limb.ply")
    if not mesh.is_file():
        raise StageError("measure", f"the run finished without {mesh}",
                         "rerun the scan (--from measure)")
    options = CompareOptions(align=False, roi=result.scan_input.info.roi)
    return compare_files(mesh, inp.truth_mesh, options)
