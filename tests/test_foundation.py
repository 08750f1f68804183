"""Foundation: config loading, input contract, runner resume/invalidation/atomicity, CLI errors."""

from __future__ import annotations

import contextlib
import hashlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from limbscan.cli import build_parser, main
from limbscan.config import PipelineConfig, build_config, from_dict, load_preset, overlay
from limbscan.errors import ConfigError, InputError, LimbscanError, StageError
from limbscan.inputs import ScanInput, inspect_folder
from limbscan.pipeline import run_scan
from limbscan.runner import STAGES, Stage, read_done, run_pipeline, select_stages
from limbscan.scanfolder import STAGE_FOLDERS, ScanFolder, default_work_dir

CAMERA = "model: PINHOLE\nwidth: 640\nheight: 480\nfx: 500.0\nfy: 500.0\ncx: 319.5\ncy: 239.5\n"


def make_scan(root: Path, kind: str = "video", camera: bool = True) -> Path:
    folder = root / "scan"
    folder.mkdir()
    if kind == "video":
        (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)))
    elif kind == "stills":
        photos = folder / "photos"
        photos.mkdir()
        for i in range(3):
            (photos / f"IMG_{i:04d}.jpg").write_bytes(b"\xff\xd8\xff" + bytes([i]) * 64)
    if camera:
        (folder / "camera.yaml").write_text(CAMERA)
    return folder


def tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- small real stages

CALLS: dict[str, int] = {}


def _writer(name: str, folder_key: str) -> Any:
    def run(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
        CALLS[name] = CALLS.get(name, 0) + 1
        out = scan.stage_dir(folder_key)
        upstream = ""
        keys = list(STAGE_FOLDERS)
        i = keys.index(folder_key)
        if i > 0:
            prev = scan.stage_dir(keys[i - 1]) / "out.txt"
            upstream = prev.read_text()
        # reads the input, writes a product of it and of its config
        cam = scan_input.camera_yaml.read_text()
        (out / "out.txt").write_text(f"{name}:{config.frames.target_frames}:{len(cam)}|{upstream}")
        return {"bytes": len(cam)}
    return run


def small_stages() -> list[Stage]:
    return [
        Stage("frames", _writer("frames", "frames"), ("frames",)),
        Stage("masks", _writer("masks", "masks"), ("masks",)),
        Stage("markers", _writer("markers", "markers"), ("markers",)),
    ]


@pytest.fixture(autouse=True)
def _reset_calls() -> None:
    CALLS.clear()


def test_presets_load_and_are_typed() -> None:
    for name in ("video", "photo", "fullframe", "fast", "ci"):
        cfg = load_preset(name)
        assert isinstance(cfg, PipelineConfig)
    assert load_preset("ci").frames.target_frames < load_preset("video").frames.target_frames


def test_unknown_key_names_key_and_file(tmp_path: Path) -> None:
    bad = tmp_path / "over.yaml"
    bad.write_text("sfm:\n  max_imag_size: 100\n")
    with pytest.raises(ConfigError) as err:
        build_config("video", config_file=bad)
    assert "sfm.max_imag_size" in str(err.value) and str(bad) in str(err.value)


def test_wrong_type_is_an_error() -> None:
    with pytest.raises(ConfigError, match=r"dense\.voxel_mm"):
        from_dict(PipelineConfig, {"dense": {"voxel_mm": "fine"}}, "x.yaml")
    with pytest.raises(ConfigError, match=r"masks\.backend"):
        from_dict(PipelineConfig, {"masks": {"backend": "magic"}}, "x.yaml")
    cfg = overlay(PipelineConfig(), {"dense": {"voxel_mm": 2}}, "x.yaml")
    assert cfg.dense.voxel_mm == 2.0 and isinstance(cfg.dense.voxel_mm, float)


def test_scan_yaml_overrides_are_strict(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    (folder / "scan.yaml").write_text("config:\n  frames:\n    target_frame: 3\n")
    with pytest.raises(ConfigError, match=r"frames\.target_frame"):
        run_scan(folder, tmp_path / "w")


@pytest.mark.parametrize("case", ["missing", "empty", "mixed", "no_camera", "bad_camera"])
def test_bad_input_folders_give_one_line_errors(tmp_path: Path, case: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    if case == "missing":
        folder = tmp_path / "nope"
    elif case == "empty":
        folder = tmp_path / "empty"
        folder.mkdir()
    elif case == "mixed":
        folder = make_scan(tmp_path, "video")
        (folder / "IMG_1.jpg").write_bytes(b"\xff\xd8\xff")
    elif case == "no_camera":
        folder = make_scan(tmp_path, "stills", camera=False)
    else:
        folder = make_scan(tmp_path, "video")
        (folder / "camera.yaml").write_text(CAMERA.replace("cx: 319.5", "cx: 900.0"))
    code = main(["run", str(folder), "--work", str(tmp_path / "work")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    last = err[-1]
    assert last.startswith("limbscan: error:") and "Traceback" not in "\n".join(err)
    assert "fix:" in last or case == "bad_camera"
    expected = {"missing": "does not exist", "empty": "no video", "mixed": "both a video",
                "no_camera": "camera.yaml is missing", "bad_camera": "principal point"}[case]
    assert expected in last


def test_debug_shows_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(tmp_path / "nope"), "--debug"])
    assert code != 0
    assert "Traceback" in capsys.readouterr().err


def test_work_folder_default_and_not_inside_input(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    assert default_work_dir(folder) == (tmp_path / "scan.limbscan").resolve()
    with pytest.raises(InputError, match="inside the input folder"):
        ScanFolder(folder, folder / "work")


def test_stage_selection() -> None:
    names = [s.name for s in select_stages(STAGES, "sfm", "smooth", None)]
    assert names == ["sfm", "dense", "smooth"]
    assert [s.name for s in select_stages(STAGES, None, None, "masks")] == ["masks"]
    with pytest.raises(InputError):
        select_stages(STAGES, "dense", "frames", None)
    with pytest.raises(InputError):
        select_stages(STAGES, "frames", None, "masks")


def test_resume_skips_done_stages(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    scan_input = inspect_folder(folder)
    scan = ScanFolder(folder, tmp_path / "work")
    cfg = PipelineConfig()
    first = run_pipeline(scan, cfg, scan_input, stages=small_stages())
    assert [o.status for o in first] == ["ran", "ran", "ran"]
    second = run_pipeline(scan, cfg, scan_input, stages=small_stages())
    assert [o.status for o in second] == ["skipped", "skipped", "skipped"]
    assert CALLS == {"frames": 1, "masks": 1, "markers": 1}
    timings = json.loads(scan.timings_file.read_text())
    assert set(timings["stages"]) == {"frames", "masks", "markers"}
    assert all(v["peak_mb"] > 0 for v in timings["stages"].values())
    forced = run_pipeline(scan, cfg, scan_input, stages=small_stages(), only="masks", force=True)
    assert [o.status for o in forced] == ["ran"] and CALLS["masks"] == 2


def test_config_change_reruns_that_stage_and_later(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    scan_input = inspect_folder(folder)
    scan = ScanFolder(folder, tmp_path / "work")
    run_pipeline(scan, PipelineConfig(), scan_input, stages=small_stages())
    cfg = overlay(PipelineConfig(), {"masks": {"threshold": 0.6}}, "test")
    out = run_pipeline(scan, cfg, scan_input, stages=small_stages())
    assert [o.status for o in out] == ["skipped", "ran", "ran"]
    # a change of the inputs re-runs everything
    (folder / "camera.yaml").write_text(CAMERA.replace("fx: 500.0", "fx: 510.0"))
    out = run_pipeline(scan, cfg, inspect_folder(folder), stages=small_stages())
    assert [o.status for o in out] == ["ran", "ran", "ran"]


def test_from_needs_earlier_stages_done(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    scan = ScanFolder(folder, tmp_path / "work")
    with pytest.raises(StageError, match="has not been run"):
        run_pipeline(scan, PipelineConfig(), inspect_folder(folder), stages=small_stages(),
                     from_stage="markers")


def test_failed_stage_leaves_no_output(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    scan = ScanFolder(folder, tmp_path / "work")

    def broken(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
        (scan.stage_dir("masks") / "half.txt").write_text("half")
        raise StageError("masks", "could not segment", "try grabcut")

    stages = [small_stages()[0], Stage("masks", broken, ("masks",))]
    with pytest.raises(StageError):
        run_pipeline(scan, PipelineConfig(), inspect_folder(folder), stages=stages)
    assert not scan.final_stage_dir("masks").exists()
    assert not scan.partial_dir("masks").exists()
    assert read_done(scan, "frames") is not None
    timings = json.loads(scan.timings_file.read_text())
    assert timings["stages"]["masks"]["status"] == "failed"


KILLER = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    from limbscan.config import PipelineConfig
    from limbscan.inputs import inspect_folder
    from limbscan.runner import Stage, run_pipeline
    from limbscan.scanfolder import ScanFolder

    def frames(scan, config, scan_input):
        out = scan.stage_dir("frames") / "out.txt"
        with open(out, "w") as f:
            f.write("partial")
            f.flush()
            os._exit(9)   # killed mid-write

    folder, work = Path(sys.argv[1]), Path(sys.argv[2])
    run_pipeline(ScanFolder(folder, work), PipelineConfig(), inspect_folder(folder),
                 stages=[Stage("frames", frames, ("frames",))])
""")


def test_killed_stage_is_not_trusted(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    work = tmp_path / "work"
    script = tmp_path / "killer.py"
    script.write_text(KILLER)
    proc = subprocess.run([sys.executable, str(script), str(folder), str(work)], check=False)
    assert proc.returncode == 9
    scan = ScanFolder(folder, work)
    assert scan.partial_dir("frames").exists()          # the half-written build is left behind ...
    assert read_done(scan, "frames") is None            # ... but nothing is published
    out = run_pipeline(scan, PipelineConfig(), inspect_folder(folder), stages=small_stages()[:1])
    assert out[0].status == "ran"
    assert not scan.partial_dir("frames").exists()
    assert (scan.final_stage_dir("frames") / "out.txt").read_text().startswith("frames:")


def test_input_folder_is_byte_identical_after_a_run(tmp_path: Path) -> None:
    folder = make_scan(tmp_path)
    (folder / "scan.yaml").write_text("markers: {dictionary: DICT_4X4_50, size_mm: 20}\nlimb: TT\n")
    before = tree_digest(folder)
    scan = ScanFolder(folder)          # default work folder, next to the input
    run_pipeline(scan, PipelineConfig(), inspect_folder(folder), stages=small_stages())
    with contextlib.suppress(LimbscanError):      # the real stage, whatever its outcome
        run_scan(folder, to="frames")
    assert tree_digest(folder) == before
    assert sorted(p.name for p in folder.iterdir()) == ["camera.yaml", "scan.yaml", "video.mp4"]
    assert scan.work_dir.is_dir()


def test_help_lists_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    top = capsys.readouterr().out
    for cmd in ("run", "synth", "measure", "compare", "repeatability", "study", "calibrate",
                "targets", "batch"):
        assert cmd in top
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--help"])
    text = capsys.readouterr().out
    for opt in ("--work", "--config", "--preset", "--from", "--to", "--only", "--force", "--debug"):
        assert opt in text
    proc = subprocess.run([sys.executable, "-m", "limbscan.cli", "--help"], capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 0 and "limbscan" in proc.stdout


def test_native_stderr_goes_to_the_log_and_the_console_log_stays(tmp_path: Path,
                                                                 capfd: pytest.CaptureFixture[str]
                                                                 ) -> None:
    import io
    import logging
    import os

    from limbscan.logs import setup_console
    from limbscan.tools import native_stderr_to

    setup_console()
    handler = next(h for h in logging.getLogger("limbscan").handlers
                   if getattr(h, "_limbscan_console", False))
    closed = io.StringIO()
    closed.close()
    handler.setStream(closed)     # a console stream closed under it (an earlier test's capture)
    log = tmp_path / "tool.log"
    with native_stderr_to(log):
        os.write(2, b"native line from a C library\n")
        logging.getLogger("limbscan.test").warning("python line")
    assert handler.stream is closed                    # put back as it was
    assert "native line from a C library" in log.read_text()
    assert "native line" not in capfd.readouterr().err
    setup_console()
