"""End to end: `limbscan run` on a small rendered synthetic scan, checked against its ground truth.

Real components throughout (ffmpeg, onnxruntime, OpenCV ArUco, pycolmap, Open3D, PyMeshLab,
trimesh). The scan is the ``ci`` preset (960x540, a short three-ring path).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import pytest
import trimesh

from limbscan.cli import main
from limbscan.pipeline import RunResult, compare_with_truth, run_scan
from limbscan.runner import STAGE_NAMES
from limbscan.scanfolder import ScanFolder


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run_result(synth_scan: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
               ) -> tuple[RunResult, dict[str, str]]:
    scan = synth_scan("tt-conical", "ci", 0)
    before = _digest(scan)
    work = tmp_path_factory.mktemp("e2e") / "work"
    result = run_scan(scan, work, preset="ci")
    assert [o.status for o in result.outcomes] == ["ran"] * 7
    return result, before


@pytest.mark.slow
def test_run_produces_the_contract_files(run_result: tuple[RunResult, dict[str, str]]) -> None:
    result, before = run_result
    scan = result.folder
    for name in ("limb.ply", "limb.stl", "limb.obj", "measurements.json"):
        assert scan.result_file(name).is_file(), name
    meas = result.measurements
    assert meas is not None
    assert set(meas) >= {"volume_ml", "surface_area_cm2", "roi_length_mm", "slices"}
    assert len(meas["slices"]) == 10
    assert result.report_html.is_file()
    timings = json.loads(scan.timings_file.read_text())
    assert list(timings["stages"]) == ["frames", "masks", "markers", "sfm", "dense", "smooth",
                                       "measure"]
    assert _digest(result.input_dir) == before         # the input folder is untouched
    mesh = trimesh.load(scan.result_file("limb.stl"), force="mesh")
    assert mesh.is_watertight or abs(mesh.volume) > 0


@pytest.mark.slow
def test_accuracy_against_ground_truth(run_result: tuple[RunResult, dict[str, str]]) -> None:
    result, _ = run_result
    assert result.scan_input.info.roi.height_mm is not None   # the scan's own ROI is used
    m = compare_with_truth(result).to_json()["figures"]
    # Measured on this scan (2026-12-18, commit 3d42290, 2 threads): RMSE 0.14 mm, MRE -0.05 mm,
    # VErel -0.15 %, Hausdorff 0.80 mm (COLMAP's thread count changes the SfM model slightly).
    # RMSE is held to about twice that; MRE, VErel and Hausdorff to the clinical thresholds.
    assert m["rmse_mm"] <= 0.35
    assert abs(m["mre_mm"]) <= 0.25
    assert abs(m["volume_error_pct"]) <= 1.0
    assert m["hausdorff_mm"] <= 1.8
    sfm = json.loads(result.folder.sfm_report.read_text())
    assert sfm["registered_fraction"] >= 0.95


@pytest.mark.slow
def test_rerun_from_the_command_line_skips_every_stage(run_result: tuple[RunResult, dict[str, str]]
                                                       ) -> None:
    result, _ = run_result
    scan = ScanFolder(result.input_dir, result.work_dir)
    done = {s: scan.done_file(s).read_bytes() for s in STAGE_NAMES}
    assert main(["run", str(result.input_dir), "--work", str(result.work_dir), "--preset", "ci"]) == 0
    assert {s: scan.done_file(s).read_bytes() for s in STAGE_NAMES} == done
