"""The staged runner: one ordered list of stages over a :class:`ScanFolder`.

A stage is run, skipped or re-run by the hash in its ``done.json``: the hash
covers the stage's own config sections, the scan's inputs (``camera.yaml``,
``scan.yaml`` and, for the first stage, the media files), the hash of the stage
before it (so a change upstream invalidates everything after it) and the
versions of the tools it uses. ``done.json`` is written last, inside the
temporary stage folder, which is then renamed into place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import resource
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from limbscan import __version__
from limbscan.config import PipelineConfig, to_dict
from limbscan.errors import InputError, LimbscanError, StageError
from limbscan.fileio import read_json_dict, write_json
from limbscan.inputs import ScanInput
from limbscan.scanfolder import STAGE_FOLDERS, ScanFolder

log = logging.getLogger(__name__)

StageFunc = Callable[[ScanFolder, PipelineConfig, ScanInput], dict[str, Any]]


@dataclass(frozen=True)
class Stage:
    """One pipeline stage.

    ``func`` is ``"module:function"`` (imported lazily, so ``--help`` stays fast)
    or a callable taking ``(scan, config, scan_input)`` and returning a summary dict.
    """

    name: str
    func: str | StageFunc
    config_keys: tuple[str, ...]
    tools: tuple[str, ...] = ()
    description: str = ""

    def resolve(self) -> StageFunc:
        if callable(self.func):
            return self.func
        module, _, attr = self.func.partition(":")
        fn: StageFunc = getattr(importlib.import_module(module), attr)
        return fn


STAGES: tuple[Stage, ...] = (
    Stage("frames", "limbscan.stages.frames:extract_frames", ("frames",),
          ("opencv-contrib-python-headless", "av"), "select sharp frames from the video/photos"),
    Stage("markers", "limbscan.stages.markers:map_markers", ("markers",),
          ("opencv-contrib-python-headless", "scipy"), "ArUco marker map: scale and poses"),
    Stage("masks", "limbscan.stages.masks:segment", ("masks",),
          ("onnxruntime", "opencv-contrib-python-headless"), "segment the limb and its base"),
    Stage("sfm", "limbscan.stages.sfm:reconstruct_sparse", ("sfm",), ("pycolmap",),
          "COLMAP structure-from-motion, aligned to the marker frame"),
    Stage("dense", "limbscan.stages.dense:reconstruct_dense", ("dense",),
          ("open3d-cpu", "opencv-contrib-python-headless"), "dense surface reconstruction"),
    Stage("smooth", "limbscan.stages.smooth:smooth", ("smooth",), ("pymeshlab", "trimesh"),
          "clean-up and surface-preserving smoothing"),
    Stage("measure", "limbscan.stages.measure:measure", ("measure",), ("trimesh",),
          "ROI volume, perimeters and exports"),
)

STAGE_NAMES = tuple(s.name for s in STAGES)


def tool_versions(names: Sequence[str]) -> dict[str, str]:
    out = {"limbscan": __version__}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _file_signature(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def input_signature(scan_input: ScanInput, with_media: bool) -> dict[str, str]:
    files = [scan_input.camera_yaml]
    if scan_input.scan_yaml is not None:
        files.append(scan_input.scan_yaml)
    if with_media:
        files += list(scan_input.media)
    return {str(p.relative_to(scan_input.folder)): _file_signature(p) for p in files}


def stage_hash(stage: Stage, config: PipelineConfig, scan_input: ScanInput,
               upstream: str, first: bool) -> str:
    payload = {
        "stage": stage.name,
        "config": {k: to_dict(getattr(config, k)) for k in stage.config_keys},
        "scan": to_dict(scan_input.info),
        "inputs": input_signature(scan_input, with_media=first),
        "upstream": upstream,
        "tools": tool_versions(stage.tools),
    }
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def read_done(scan: ScanFolder, stage: str) -> dict[str, Any] | None:
    return read_json_dict(scan.done_file(stage))


class PeakMemory:
    """Peak resident memory of this process (and finished children) during a block.

    Resets the kernel's high-water mark through ``/proc/self/clear_refs`` where
    allowed; otherwise samples ``VmRSS`` in a background thread.
    """

    def __init__(self) -> None:
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_ok = False

    @staticmethod
    def _status(field: str) -> float:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith(field + ":"):
                    return float(line.split()[1]) / 1024.0
        except OSError:
            pass
        return 0.0

    def __enter__(self) -> PeakMemory:
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self._reset_ok = True
        except OSError:
            self._reset_ok = False
        self._children_before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        self._sampled = self._status("VmRSS")
        if not self._reset_ok:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.05):
            self._sampled = max(self._sampled, self._status("VmRSS"))

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        own = self._status("VmHWM") if self._reset_ok else self._sampled
        children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        child_peak = children if children > self._children_before else 0.0
        self.peak_mb = max(own, child_peak)


@dataclass
class StageOutcome:
    name: str
    status: str  # "ran", "skipped", "failed"
    seconds: float = 0.0
    peak_mb: float = 0.0
    summary: dict[str, Any] = dataclasses.field(default_factory=dict)
    error: str = ""


def select_stages(stages: Sequence[Stage], from_stage: str | None, to_stage: str | None,
                  only: str | None) -> list[Stage]:
    names = [s.name for s in stages]
    for label, value in (("--from", from_stage), ("--to", to_stage), ("--only", only)):
        if value is not None and value not in names:
            raise InputError(f"{label} {value}: unknown stage", f"use one of {', '.join(names)}")
    if only is not None:
        if from_stage or to_stage:
            raise InputError("--only cannot be combined with --from/--to",
                             "give either --only STAGE or a --from/--to range")
        return [s for s in stages if s.name == only]
    lo = names.index(from_stage) if from_stage else 0
    hi = names.index(to_stage) if to_stage else len(names) - 1
    if lo > hi:
        raise InputError(f"--from {from_stage} comes after --to {to_stage}",
                         f"stages run in this order: {', '.join(names)}")
    return list(stages[lo:hi + 1])


def run_pipeline(
    scan: ScanFolder,
    config: PipelineConfig,
    scan_input: ScanInput,
    stages: Sequence[Stage] = STAGES,
    from_stage: str | None = None,
    to_stage: str | None = None,
    only: str | None = None,
    force: bool = False,
) -> list[StageOutcome]:
    """Run the selected stages in order, skipping those whose hash matches."""
    selected = {s.name for s in select_stages(stages, from_stage, to_stage, only)}
    scan.create()
    scan.clean_partials()
    outcomes: list[StageOutcome] = []
    upstream = ""
    for i, stage in enumerate(stages):
        if stage.name not in STAGE_FOLDERS:
            raise StageError(stage.name, "has no work folder")
        digest = stage_hash(stage, config, scan_input, upstream, first=(i == 0))
        done = read_done(scan, stage.name)
        if stage.name not in selected:
            # Stages outside the selection keep their outputs; their recorded hash feeds
            # the next stage so that a later stage still sees upstream changes.
            if done is None and any(s.name in selected for s in stages[i + 1:]):
                raise StageError(stage.name, "has not been run yet",
                                 f"run it first (e.g. --from {stage.name})")
            upstream = done["hash"] if done else digest
            continue
        if done is not None and done.get("hash") == digest and not force:
            log.info("%-8s up to date, skipped", stage.name)
            outcomes.append(StageOutcome(stage.name, "skipped", summary=done.get("summary", {})))
            upstream = digest
            continue
        log.info("%-8s running: %s", stage.name, stage.description)
        func = stage.resolve()
        start = time.perf_counter()
        try:
            with PeakMemory() as mem, scan.building(stage.name) as out:
                summary = func(scan, config, scan_input) or {}
                write_json(out / "done.json", {
                    "stage": stage.name, "hash": digest, "summary": summary,
                    "seconds": round(time.perf_counter() - start, 3),
                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    "config": {k: to_dict(getattr(config, k)) for k in stage.config_keys},
                    "tools": tool_versions(stage.tools),
                })
        except LimbscanError as exc:
            outcomes.append(StageOutcome(stage.name, "failed", time.perf_counter() - start,
                                         error=exc.one_line()))
            _write_timings(scan, outcomes)
            raise
        elapsed = time.perf_counter() - start
        outcomes.append(StageOutcome(stage.name, "ran", elapsed, mem.peak_mb, summary))
        log.info("%-8s done in %.1f s (peak %.0f MB)", stage.name, elapsed, mem.peak_mb)
        _write_timings(scan, outcomes)
        upstream = digest
    _write_timings(scan, outcomes)
    return outcomes


def _write_timings(scan: ScanFolder, outcomes: Sequence[StageOutcome]) -> None:
    """Merge this run's figures into ``report/timings.json`` (stages not run keep theirs)."""
    path = scan.timings_file
    data = read_json_dict(path) or {}
    stages = data.get("stages", {}) if isinstance(data.get("stages"), dict) else {}
    for o in outcomes:
        if o.status == "skipped" and o.name in stages:
            stages[o.name]["status"] = "skipped"
            continue
        stages[o.name] = {"status": o.status, "seconds": round(o.seconds, 3),
                          "peak_mb": round(o.peak_mb, 1), "error": o.error}
    ordered = {n: stages[n] for n in STAGE_FOLDERS if n in stages}
    total = sum(v["seconds"] for v in ordered.values())
    write_json(path, {"stages": ordered, "total_seconds": round(total, 3),
                      "peak_mb": max((v["peak_mb"] for v in ordered.values()), default=0.0)})
