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
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from limbscan import __version__
from limbscan.config import PipelineConfig, to_dict
from limbscan.errors import InputError, LimbscanError, StageError
from limbscan.fileio import read_json_dict, write_json
from limbscan.inputs import ScanInput
from limbscan.lock import WorkFolderLock
from limbscan.manifest import build_manifest, check_manifest, file_sha256, manifest_digest
from limbscan.memory import PeakMemory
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
    scan_keys: tuple[str, ...] = ()
    """The ``scan.yaml`` fields (:class:`~limbscan.inputs.ScanInfo`) the stage reads (part
    of the hash; editing ``notes`` re-runs nothing)."""
    fingerprint: str | None = None
    """``"module:function"`` taking the config and returning what else the output depends
    on (external programs found at run time, e.g. OpenMVS's versions): part of the hash."""

    def resolve(self) -> StageFunc:
        fn: StageFunc = _load(self.func)
        return fn

    def external(self, config: PipelineConfig) -> Any:
        return _load(self.fingerprint)(config) if self.fingerprint else None


def _load(ref: str | Callable[..., Any]) -> Any:
    if callable(ref):
        return ref
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


STAGES: tuple[Stage, ...] = (
    Stage("frames", "limbscan.stages.frames:extract_frames", ("frames",),
          ("opencv-contrib-python-headless", "av"), "select sharp frames from the video/photos",
          fingerprint="limbscan.frames.video:fingerprint"),
    Stage("markers", "limbscan.stages.markers:map_markers", ("markers",),
          ("opencv-contrib-python-headless", "scipy"), "ArUco marker map: scale and poses",
          scan_keys=("markers",)),
    Stage("masks", "limbscan.stages.masks:segment", ("masks",),
          ("onnxruntime", "opencv-contrib-python-headless"), "segment the limb and its base",
          scan_keys=("markers",)),
    Stage("sfm", "limbscan.stages.sfm:reconstruct_sparse", ("sfm",), ("pycolmap",),
          "COLMAP structure-from-motion, aligned to the marker frame"),
    Stage("dense", "limbscan.stages.dense:reconstruct_dense", ("dense",),
          ("open3d-cpu", "opencv-contrib-python-headless"), "dense surface reconstruction",
          fingerprint="limbscan.dense.openmvs:fingerprint"),
    Stage("smooth", "limbscan.stages.smooth:smooth", ("smooth",), ("pymeshlab", "trimesh"),
          "clean-up and surface-preserving smoothing"),
    Stage("measure", "limbscan.stages.measure:measure", ("measure",), ("trimesh",),
          "ROI volume, perimeters and exports", scan_keys=("roi", "limb", "side", "subject")),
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


def input_signature(scan_input: ScanInput) -> dict[str, str]:
    """SHA-256 of the media and camera.yaml (what the first stage reads; every later stage
    sees them through the hash chain)."""
    files = [scan_input.camera_yaml, *scan_input.media]
    return {p.relative_to(scan_input.folder).as_posix(): file_sha256(p) for p in files}


def stage_hash(stage: Stage, config: PipelineConfig, scan_input: ScanInput, upstream: str,
               first: bool, external: Any = None) -> str:
    """What a stage's output is a function of: its config sections, the scan.yaml fields it
    reads, the media (first stage), the upstream chain (the stage before: its hash and the
    content of its outputs), the tool versions and what else it depends on (``external``)."""
    info = to_dict(scan_input.info)
    payload: dict[str, Any] = {
        "stage": stage.name,
        "config": {k: to_dict(getattr(config, k)) for k in stage.config_keys},
        "scan": {k: info[k] for k in stage.scan_keys},
        "upstream": upstream,
        "tools": tool_versions(stage.tools),
    }
    if first:
        payload["inputs"] = input_signature(scan_input)
    if external is not None:
        payload["external"] = external
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def chain_digest(done: dict[str, Any]) -> str:
    """What the next stage builds on: this stage's hash and the content of its outputs."""
    return hashlib.sha256(f"{done.get('hash')}:{done.get('outputs_digest')}".encode()).hexdigest()


def read_done(scan: ScanFolder, stage: str) -> dict[str, Any] | None:
    return read_json_dict(scan.done_file(stage))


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
    states: dict[str, str] | None = None,
) -> list[StageOutcome]:
    """Run the selected stages in order under the work folder's lock.

    A finished stage is skipped only when its ``done.json`` hash matches (config, inputs,
    tools, and the chain of the stages before it, content included) and its outputs match
    the manifest in ``done.json``; otherwise it is re-run. A stage outside the selection
    must be current for a selected stage after it to run. ``states`` (when given) gets
    each stage's state at the end: ``current``, ``stale`` (outputs from an earlier config
    or upstream, or damaged) or ``missing``. ``result/`` is republished from the measure
    stage when that is current and removed otherwise, also when a stage fails."""
    selected = {s.name for s in select_stages(stages, from_stage, to_stage, only)}
    states = {} if states is None else states
    with WorkFolderLock(scan.work_dir):
        scan.create()
        scan.clean_partials()
        externals = {s.name: s.external(config) for s in stages if s.name in selected}
        outcomes: list[StageOutcome] = []
        try:
            _run_stages(scan, config, scan_input, stages, selected, force, externals,
                        outcomes, states)
        finally:
            for stage in stages:
                states.setdefault(stage.name, "stale" if read_done(scan, stage.name) else "missing")
            _write_timings(scan, outcomes, states)
            if "measure" in states:
                _publish(scan, current=states["measure"] == "current")
    return outcomes


def _external(stage: Stage, config: PipelineConfig, externals: dict[str, Any]) -> Any:
    """A selected stage's fingerprint was taken before any work (a missing tool fails the
    run at once); an unselected one's only decides whether it is current."""
    if stage.name in externals:
        return externals[stage.name]
    try:
        return stage.external(config)
    except LimbscanError:
        return {"unavailable": True}


def _current(scan: ScanFolder, stage: Stage, expected: str) -> tuple[dict[str, Any] | None, str]:
    """(done.json, "") when the stage's outputs are current; (done or None, why not)."""
    done = read_done(scan, stage.name)
    if done is None:
        return None, ("its done.json is unreadable" if scan.done_file(stage.name).exists()
                      else "it has not run yet")
    if done.get("hash") != expected:
        return done, "its config, inputs or an earlier stage changed"
    problem = check_manifest(scan.final_stage_dir(stage.name), done.get("outputs"))
    if problem:
        return done, problem
    return done, ""


def _run_stages(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput,
                stages: Sequence[Stage], selected: set[str], force: bool,
                externals: dict[str, Any], outcomes: list[StageOutcome],
                states: dict[str, str]) -> None:
    chain = ""
    for i, stage in enumerate(stages):
        if stage.name not in STAGE_FOLDERS:
            raise StageError(stage.name, "has no work folder")
        expected = stage_hash(stage, config, scan_input, chain, first=(i == 0),
                              external=_external(stage, config, externals))
        done, why = _current(scan, stage, expected)
        if stage.name not in selected:
            if why:
                states[stage.name] = "stale" if done else "missing"
                if any(s.name in selected for s in stages[i + 1:]):
                    if done is None:
                        raise StageError(stage.name, "has not been run yet",
                                         f"run it first (e.g. --from {stage.name})")
                    raise StageError(stage.name, f"is not up to date ({why})",
                                     f"run it again first (--from {stage.name})")
                return  # nothing selected depends on it; run_pipeline marks the rest
            states[stage.name] = "current"
            assert done is not None
            chain = chain_digest(done)
            continue
        if not why and not force:
            assert done is not None
            log.info("%-8s up to date, skipped", stage.name)
            outcomes.append(StageOutcome(stage.name, "skipped", summary=done.get("summary", {})))
            states[stage.name] = "current"
            chain = chain_digest(done)
            continue
        if done is not None and why:
            log.info("%-8s re-running: %s", stage.name, why)
        done = _run_stage(scan, config, scan_input, stage, expected, outcomes)
        states[stage.name] = "current"
        chain = chain_digest(done)


def _run_stage(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput, stage: Stage,
               digest: str, outcomes: list[StageOutcome]) -> dict[str, Any]:
    log.info("%-8s running: %s", stage.name, stage.description)
    func = stage.resolve()
    start = time.perf_counter()
    try:
        with PeakMemory() as mem, scan.building(stage.name) as out:
            summary = func(scan, config, scan_input) or {}
            manifest = build_manifest(out)
            done = {
                "stage": stage.name, "hash": digest, "summary": summary,
                "seconds": round(time.perf_counter() - start, 3),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "config": {k: to_dict(getattr(config, k)) for k in stage.config_keys},
                "tools": tool_versions(stage.tools),
                "outputs_digest": manifest_digest(manifest),
                "outputs": manifest,
            }
            write_json(out / "done.json", done)
    except (LimbscanError, OSError) as exc:
        error = exc.one_line() if isinstance(exc, LimbscanError) else str(exc)
        outcomes.append(StageOutcome(stage.name, "failed", time.perf_counter() - start,
                                     error=error))
        raise
    elapsed = time.perf_counter() - start
    outcomes.append(StageOutcome(stage.name, "ran", elapsed, mem.peak_mb, summary))
    log.info("%-8s done in %.1f s (peak %.0f MB)", stage.name, elapsed, mem.peak_mb)
    _write_timings(scan, outcomes)
    return done


def _publish(scan: ScanFolder, current: bool) -> None:
    """``result/`` holds the measure stage's published files while that stage is current,
    and nothing otherwise (never an old figure beside a newer upstream)."""
    if current:
        scan.publish_results()
    elif scan.result_dir.exists() and any(scan.result_dir.iterdir()):
        log.warning("result/ removed: the measure stage is not current (see report/timings.json)")
        scan.clear_results()


def _write_timings(scan: ScanFolder, outcomes: Sequence[StageOutcome],
                   states: dict[str, str] | None = None) -> None:
    """Merge this run's figures into ``report/timings.json`` (stages not run keep theirs)
    with each stage's state (current / stale / missing) once the run is over."""
    path = scan.timings_file
    data = read_json_dict(path) or {}
    stages = data.get("stages", {}) if isinstance(data.get("stages"), dict) else {}
    for o in outcomes:
        if o.status == "skipped" and o.name in stages:
            stages[o.name]["status"] = "skipped"
            continue
        stages[o.name] = {"status": o.status, "seconds": round(o.seconds, 3),
                          "peak_mb": round(o.peak_mb, 1), "error": o.error}
    for name, state in (states or {}).items():
        if name in stages:
            stages[name]["state"] = state
    ordered = {n: stages[n] for n in STAGE_FOLDERS if n in stages}
    total = sum(v.get("seconds", 0.0) for v in ordered.values())
    write_json(path, {"stages": ordered, "total_seconds": round(total, 3),
                      "peak_mb": max((v.get("peak_mb", 0.0) for v in ordered.values()),
                                     default=0.0),
                      "states": {n: (states or {}).get(n) for n in STAGE_FOLDERS
                                 if (states or {}).get(n)}})
