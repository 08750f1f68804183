"""The work folder never hands over a wrong result: one run at a time (the lock), stages
whose outputs are damaged are re-run, and result/ and the report show current figures only.

Small real stages (they read their input and the previous stage's output and write a
product of both) stand in for the pipeline's, so each case runs in well under a second."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from limbscan.config import PipelineConfig, build_config
from limbscan.inputs import ScanInput, inspect_folder
from limbscan.lock import WorkFolderBusyError, WorkFolderLock
from limbscan.report import write_report
from limbscan.runner import STAGE_NAMES, Stage, run_pipeline
from limbscan.scanfolder import ScanFolder

CAMERA = "model: PINHOLE\nwidth: 640\nheight: 480\nfx: 500.0\nfy: 500.0\ncx: 319.5\ncy: 239.5\n"
RUNS: list[str] = []


def _scan(tmp_path: Path, scan_yaml: str = "") -> tuple[ScanFolder, ScanInput]:
    folder = tmp_path / "scan"
    folder.mkdir(exist_ok=True)
    (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)))
    (folder / "camera.yaml").write_text(CAMERA)
    if scan_yaml:
        (folder / "scan.yaml").write_text(scan_yaml)
    return ScanFolder(folder, tmp_path / "work"), inspect_folder(folder)


def _stage(name: str) -> Stage:
    def run(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
        RUNS.append(name)
        names = list(STAGE_NAMES)
        before = names[names.index(name) - 1] if name != "frames" else None
        upstream = (scan.stage_dir(before) / "out.txt").read_text() if before else ""
        text = f"{name}:{config.frames.target_frames}|{upstream}"
        (scan.stage_dir(name) / "out.txt").write_text(text)
        if name == "measure":
            (scan.stage_dir(name) / "measurements.json").write_text(
                json.dumps({"volume_ml": len(text), "slices": []}))
        return {"chars": len(text)}
    return Stage(name, run, ("frames",), scan_keys=("roi",) if name == "measure" else ())


STAGES = [_stage(n) for n in STAGE_NAMES]


@pytest.fixture(autouse=True)
def _clear_runs() -> None:
    RUNS.clear()


def _run(scan: ScanFolder, scan_input: ScanInput, config: PipelineConfig | None = None,
         **kw: Any) -> dict[str, str]:
    states: dict[str, str] = {}
    try:
        run_pipeline(scan, config or build_config("ci"), scan_input, STAGES, states=states, **kw)
    finally:
        RUNS.append("|")
    return states


def test_a_finished_run_is_skipped_and_every_stage_is_current(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path)
    assert set(_run(scan, si).values()) == {"current"}
    assert RUNS == [*STAGE_NAMES, "|"]
    RUNS.clear()
    _run(scan, si)
    assert RUNS == ["|"]
    assert json.loads(scan.result_file("measurements.json").read_text())["volume_ml"] > 0


@pytest.mark.parametrize("damage", ["delete", "truncate", "edit", "garbage_done"])
def test_damaged_outputs_are_rerun_not_trusted(tmp_path: Path, damage: str) -> None:
    scan, si = _scan(tmp_path)
    _run(scan, si)
    RUNS.clear()
    target = scan.final_stage_dir("sfm") / "out.txt"
    if damage == "delete":
        target.unlink()
    elif damage == "truncate":
        target.write_bytes(target.read_bytes()[:3])
    elif damage == "edit":
        target.write_text(target.read_text().replace("sfm", "SFM"))
    else:
        scan.done_file("sfm").write_text("{garbage")
    states = _run(scan, si)
    # sfm is re-run; its output is the same again, so the stages after it stay current
    assert RUNS == ["sfm", "|"]
    assert set(states.values()) == {"current"}
    assert (scan.final_stage_dir("sfm") / "out.txt").read_text().startswith("sfm:")


def test_a_changed_output_reruns_everything_after_it(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path)
    _run(scan, si)
    RUNS.clear()
    # frames re-run with another config: its output changes, so every later stage re-runs
    _run(scan, si, _config(tmp_path, "frames: {target_frames: 7}\n"))
    assert RUNS == [*STAGE_NAMES, "|"]


def _config(tmp_path: Path, text: str) -> PipelineConfig:
    path = tmp_path / "override.yaml"
    path.write_text(text)
    return build_config("ci", config_file=path)


def test_result_and_report_never_show_figures_of_a_stale_stage(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path)
    _run(scan, si)
    assert scan.result_file("measurements.json").is_file()
    # a new frames config, run only up to the markers: measure's figures are now stale
    states = _run(scan, si, _config(tmp_path, "frames: {target_frames: 9}\n"), to_stage="markers")
    assert states["frames"] == states["markers"] == "current"
    assert {states[n] for n in ("masks", "sfm", "dense", "smooth", "measure")} == {"stale"}
    assert not scan.result_file("measurements.json").exists()
    page = write_report(scan, si, "ci", states).read_text()
    assert "Not current" in page and "not measured yet" in page
    timings = json.loads(scan.timings_file.read_text())
    assert timings["states"]["measure"] == "stale"


def test_a_failed_stage_leaves_no_result_and_keeps_the_earlier_outputs(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path)
    _run(scan, si)
    before = (scan.final_stage_dir("dense") / "out.txt").read_bytes()

    def broken(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
        (scan.stage_dir("dense") / "out.txt").write_text("half")
        raise OSError(28, "No space left on device", str(scan.stage_dir("dense") / "out.txt"))

    stages = [Stage(s.name, broken, s.config_keys) if s.name == "dense" else s for s in STAGES]
    states: dict[str, str] = {}
    with pytest.raises(OSError):
        run_pipeline(scan, _config(tmp_path, "frames: {target_frames: 5}\n"), si, stages,
                     states=states)
    assert (scan.final_stage_dir("dense") / "out.txt").read_bytes() == before   # intact
    assert states["dense"] == "stale" and states["measure"] == "stale"
    assert not scan.result_file("measurements.json").exists()
    assert not any(p.name.endswith(".partial") for p in scan.work_dir.iterdir())


def test_editing_notes_reruns_nothing_but_a_new_roi_reruns_measure(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path, "notes: first\n")
    _run(scan, si)
    RUNS.clear()
    _, si = _scan(tmp_path, "notes: second, after a sock change\n")
    _run(scan, si)
    assert RUNS == ["|"]
    _, si = _scan(tmp_path, "notes: second\nroi: {height_mm: 120}\n")
    _run(scan, si)
    assert RUNS == ["|", "measure", "|"]


def test_from_a_later_stage_refuses_a_stale_upstream(tmp_path: Path) -> None:
    from limbscan.errors import StageError

    scan, si = _scan(tmp_path)
    _run(scan, si)
    with pytest.raises(StageError, match=r"frames.*not up to date"):
        _run(scan, si, _config(tmp_path, "frames: {target_frames: 3}\n"), from_stage="sfm")


HOLD = """
import sys, time
from pathlib import Path
from limbscan.lock import WorkFolderLock
with WorkFolderLock(Path(sys.argv[1])):
    print("locked", flush=True)
    time.sleep(60)
"""


def _holder(work: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(work)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_run_on_the_same_work_folder_is_refused(tmp_path: Path) -> None:
    scan, si = _scan(tmp_path)
    holder = _holder(scan.work_dir)
    try:
        with pytest.raises(WorkFolderBusyError, match=f"pid {holder.pid}") as err:
            _run(scan, si)
        assert err.value.exit_code == 6
        assert RUNS == ["|"]                      # nothing ran, nothing was cleaned
    finally:
        holder.terminate()
        holder.wait()
    assert set(_run(scan, si).values()) == {"current"}


def test_a_killed_holder_leaves_no_stale_lock(tmp_path: Path) -> None:
    work = tmp_path / "work"
    holder = _holder(work)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    t0 = time.perf_counter()
    with WorkFolderLock(work), WorkFolderLock(work):     # re-entrant within a process
        pass
    assert time.perf_counter() - t0 < 5


SLOW_RUN = """
import sys, time
from pathlib import Path
from limbscan.config import build_config
from limbscan.inputs import inspect_folder
from limbscan.runner import STAGE_NAMES, Stage, run_pipeline
from limbscan.scanfolder import ScanFolder

def make(name):
    def run(scan, config, scan_input):
        print("running", name, flush=True)
        names = list(STAGE_NAMES)
        before = names[names.index(name) - 1] if name != "frames" else None
        upstream = (scan.stage_dir(before) / "part_3.txt").read_text() if before else "in"
        for k in range(4):             # several files, written slowly: a kill lands mid-stage
            (scan.stage_dir(name) / f"part_{k}.txt").write_text(f"{name}{k}<{upstream}>")
            time.sleep(0.1)
        if name == "measure":
            (scan.stage_dir(name) / "measurements.json").write_text('{"volume_ml": 1}')
        return {}
    return Stage(name, run, ("frames",))

scan = ScanFolder(Path(sys.argv[1]), Path(sys.argv[2]))
print("start", flush=True)
run_pipeline(scan, build_config("ci"), inspect_folder(scan.input_dir),
             [make(n) for n in STAGE_NAMES])
"""


def _outputs(scan: ScanFolder) -> dict[str, str]:
    return {f"{s}/{p.name}": p.read_text() for s in STAGE_NAMES
            for p in sorted(scan.final_stage_dir(s).glob("part_*.txt"))}


def test_kill_at_random_moments_then_resume_gives_the_uninterrupted_result(tmp_path: Path) -> None:
    import random

    scan, _ = _scan(tmp_path)
    ref = ScanFolder(scan.input_dir, tmp_path / "reference")
    subprocess.run([sys.executable, "-c", SLOW_RUN, str(scan.input_dir), str(ref.work_dir)],
                   check=True, capture_output=True)
    expected = _outputs(ref)
    assert len(expected) == 4 * len(STAGE_NAMES)
    rng = random.Random(7)
    killed: dict[str, int] = {}
    for target in STAGE_NAMES:                 # three kills at random moments in each stage
        for _ in range(3):
            proc = subprocess.Popen([sys.executable, "-c", SLOW_RUN, str(scan.input_dir),
                                     str(scan.work_dir)], stdout=subprocess.PIPE, text=True)
            assert proc.stdout is not None
            while (line := proc.stdout.readline()) and line.strip() != f"running {target}":
                pass
            if line:
                time.sleep(rng.uniform(0.0, 0.35))
                proc.send_signal(signal.SIGKILL)
                killed[target] = killed.get(target, 0) + 1
            proc.wait()
            # whatever was published is complete: a stage folder only with its done.json
            for s in STAGE_NAMES:
                if scan.final_stage_dir(s).exists():
                    assert scan.done_file(s).is_file()
                    assert len(list(scan.final_stage_dir(s).glob("part_*.txt"))) == 4
    assert killed == dict.fromkeys(STAGE_NAMES, 3)
    subprocess.run([sys.executable, "-c", SLOW_RUN, str(scan.input_dir), str(scan.work_dir)],
                   check=True, capture_output=True)
    assert _outputs(scan) == expected
    assert scan.result_file("measurements.json").is_file()
