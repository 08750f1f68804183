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
import yaml

from limbscan.cli import main


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run_result(synth_scan: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory
               ) -> tuple[Path, Path, dict[str, str]]:
    scan = synth_scan("tt-conical", "ci", 0)
    before = _digest(scan)
    work = tmp_path_factory.mktemp("e2e") / "work"
    code = main(["run", str(scan), "--work", str(work), "--preset", "ci"])
    assert code == 0
    return scan, work, before


@pytest.mark.slow
def test_run_produces_the_contract_files(run_result: tuple[Path, Path, dict[str, str]]) -> None:
    scan, work, before = run_result
    for name in ("limb.ply", "limb.stl", "limb.obj", "measurements.json"):
        assert (work / "result" / name).is_file(), name
    meas = json.loads((work / "result" / "measurements.json").read_text())
    assert set(meas) >= {"volume_ml", "surface_area_cm2", "roi_length_mm", "slices"}
    assert len(meas["slices"]) == 10
    assert (work / "report" / "report.html").is_file()
    timings = json.loads((work / "report" / "timings.json").read_text())
    assert list(timings["stages"]) == ["frames", "masks", "markers", "sfm", "dense", "smooth",
                                       "measure"]
    assert _digest(scan) == before                     # the input folder is untouched
    mesh = trimesh.load(work / "result" / "limb.stl", force="mesh")
    assert mesh.is_watertight or abs(mesh.volume) > 0


@pytest.mark.slow
def test_accuracy_against_ground_truth(run_result: tuple[Path, Path, dict[str, str]],
                                       tmp_path: Path) -> None:
    scan, work, _ = run_result
    out = tmp_path / "compare.json"
    roi = yaml.safe_load((scan / "scan.yaml").read_text())["roi"]
    main(["compare", str(work / "result" / "limb.ply"), str(scan / "ground_truth" / "limb.ply"),
          "--no-align", "--roi-height", str(roi["height_mm"]), "--json", str(out)])
    data = json.loads(out.read_text())
    m = data["figures"]
    # Measured on this scan (2026-12-18, commit 3d42290, 2 threads): RMSE 0.14 mm, MRE -0.05 mm,
    # VErel -0.15 %, Hausdorff 0.80 mm (COLMAP's thread count changes the SfM model slightly).
    # RMSE is held to about twice that; MRE, VErel and Hausdorff to the clinical thresholds.
    assert m["rmse_mm"] <= 0.35
    assert abs(m["mre_mm"]) <= 0.25
    assert abs(m["volume_error_pct"]) <= 1.0
    assert m["hausdorff_mm"] <= 1.8
    sfm = json.loads((work / "04_sfm" / "report.json").read_text())
    assert sfm["registered_fraction"] >= 0.95


@pytest.mark.slow
def test_rerun_skips_every_stage(run_result: tuple[Path, Path, dict[str, str]]) -> None:
    scan, work, _ = run_result
    done = {p.parent.name: p.read_bytes() for p in work.glob("0*/done.json")}
    assert main(["run", str(scan), "--work", str(work), "--preset", "ci"]) == 0
    assert {p.parent.name: p.read_bytes() for p in work.glob("0*/done.json")} == done
