"""The HTML report: every section present, user strings escaped, opens in headless Chromium."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from limbscan.fileio import write_json
from limbscan.report import SECTIONS, write_report
from limbscan.scanfolder import ScanFolder

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _fake_run(tmp_path: Path) -> ScanFolder:
    folder = tmp_path / "scan<img src=x onerror=alert(1)>&"
    folder.mkdir()
    scan = ScanFolder(folder, tmp_path / "work")
    scan.create()
    mesh = trimesh.creation.cylinder(radius=50, height=150, sections=64)
    mesh.apply_translation([0, 0, 75])
    mesh.export(scan.result_file("limb.ply"))
    write_json(scan.result_file("measurements.json"), {
        "volume_ml": 1178.1, "surface_area_cm2": 550.0, "roi_length_mm": 150.0,
        "slices": [{"height_mm": float(h), "perimeter_mm": 314.16, "area_mm2": 7854.0,
                    "width_ml_mm": 100.0, "width_ap_mm": 100.0} for h in np.linspace(7.5, 142.5, 10)],
        "levels": [{"name": "MPT<b>", "height_mm": 150.0, "from_distal_mm": 150.0, "perimeter_mm": 314.16,
                    "area_mm2": 7854.0, "width_ml_mm": 100.0, "width_ap_mm": 99.5}],
        "residual_limb_length_mm": 150.0, "residual_limb_length_from": "MPT<b>",
        "shape_class": "cylindrical"})
    write_json(scan.timings_file, {"stages": {"frames": {"status": "ran", "seconds": 3.0, "peak_mb": 200},
                                              "masks": {"status": "ran", "seconds": 5.0, "peak_mb": 300}},
                                   "total_seconds": 8.0, "peak_mb": 300})
    scan.final_stage_dir("markers").mkdir(parents=True)
    write_json(scan.markers_report, {"rms_px": 1.7, "frames_used": 38,
                                     "marker_frames": {"found": 93, "used": 91}, "warnings": [
        {"message": "tag <7> seen in 2 frames", "advice": "film the base all around"}]})
    return scan


def test_report_has_every_section_and_escapes(tmp_path: Path) -> None:
    scan = _fake_run(tmp_path)
    page = write_report(scan, None, "ci").read_text()
    for section in SECTIONS:
        assert f'id="{section}"' in page
    assert "<img src=x" not in page and "scan&lt;img src=x onerror=alert(1)&gt;&amp;" in page
    assert "tag &lt;7&gt;" in page
    assert "1178.1 mL" in page
    assert "Standard levels" in page and "MPT&lt;b&gt;" in page and "<td>99.5</td>" in page
    assert "shape <b>cylindrical</b>" in page
    assert "above 1 px" in page                    # derived warning from the marker RMS
    assert "38 frames used (and 91 further video frames for the map alone)" in page
    assert page.count("data:image/png;base64,") >= 3   # mesh renders, perimeters, timings


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is installed by scripts/setup.sh")
def test_report_opens_in_headless_chromium(tmp_path: Path) -> None:
    scan = _fake_run(tmp_path)
    page = write_report(scan, None, "ci")
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", page.as_uri()], capture_output=True,
                         text=True, timeout=120, check=True).stdout
    for section in SECTIONS:
        assert f'id="{section}"' in dom
    assert '<img src="x"' not in dom and "scan&lt;img src=x" in dom   # the folder name stayed text
    shot = tmp_path / "shot.png"
    subprocess.run([str(CHROMIUM), *flags, f"--screenshot={shot}", "--window-size=1200,3000",
                    page.as_uri()], capture_output=True, timeout=120, check=True)
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] >= 1000
    # the page shows pictures, not just text: many distinct colours
    assert len(np.unique(img.reshape(-1, 3)[::97], axis=0)) > 50
    data = json.loads(dom.split("id=\"limbscan-data\">")[1].split("</script>")[0]
                      .replace("&quot;", '"'))
    assert data["warnings"] == 2
