"""Lens distortion through the whole pipeline: a ``ci`` scan rendered through strong
barrel distortion (k1 = -0.4, a phone's wide main camera uncorrected; camera.yaml model
OPENCV with the true coefficients). Stage C undistorts the corner observations, stage D
hands COLMAP undistorted PINHOLE images and stage E densifies those, so the final mesh
must meet the same accuracy as the undistorted scan of tests/test_e2e.py."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from limbscan.inputs import InputFolder
from limbscan.pipeline import compare_with_truth, run_scan


@pytest.mark.slow
def test_strong_radial_distortion_end_to_end(synth_scan: Callable[..., Path],
                                             tmp_path: Path) -> None:
    scan = synth_scan("tt-conical", "ci", 0, distortion=(-0.4, 0.15))
    camera = InputFolder(scan).load_camera()
    assert camera.model == "OPENCV" and camera.k1 == pytest.approx(-0.4)
    result = run_scan(scan, tmp_path / "work", preset="ci")
    assert [o.status for o in result.outcomes] == ["ran"] * 7
    markers = json.loads(result.folder.markers_report.read_text())
    assert markers["planarity_rms_mm"] < 0.05 and markers["frame_rms_px"]["max"] < 1.0
    sfm = json.loads(result.folder.sfm_report.read_text())
    assert sfm["registered_fraction"] >= 0.95
    m = compare_with_truth(result).to_json()["figures"]
    # the thresholds of the undistorted e2e scan (tests/test_e2e.py)
    assert m["rmse_mm"] <= 0.35
    assert abs(m["mre_mm"]) <= 0.25
    assert abs(m["volume_error_pct"]) <= 1.0
    assert m["hausdorff_mm"] <= 1.8
