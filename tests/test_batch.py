"""limbscan batch: local process pool and a Dask LocalCluster over the same real scans.

The scans are real synthetic scans run through the real stages; to keep the suite fast the
batch stops after the frames stage (``--to frames``); the full pipeline is covered end to end
in test_e2e.py.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from limbscan.batch import (
    ScanJob,
    ScanResult,
    collect_measurements,
    discover_scans,
    run_dask,
    run_local,
    work_folders,
)
from limbscan.cli import main
from limbscan.errors import InputError
from limbscan.fileio import write_json
from limbscan.scanfolder import ScanFolder


@pytest.fixture(scope="module")
def study(synth_scan: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = synth_scan("tt-conical", "ci", 0)
    root = tmp_path_factory.mktemp("study")
    for name in ("scan_a", "scan_b"):
        dst = root / name
        dst.mkdir()
        for f in ("video.mp4", "camera.yaml", "scan.yaml"):
            shutil.copy2(src / f, dst / f)
    broken = root / "scan_broken"
    broken.mkdir()
    shutil.copy2(src / "camera.yaml", broken / "camera.yaml")
    (broken / "video.mp4").write_bytes(b"this is not a video")
    return root


def _rows(path: Path) -> dict[str, dict[str, str]]:
    with open(path, newline="") as f:
        return {r["scan"]: r for r in csv.DictReader(f)}


def _jobs(study: Path, work_root: Path, n_jobs: int) -> list[ScanJob]:
    """The jobs `limbscan batch STUDY --work-root WORK_ROOT --to frames --preset ci` runs."""
    folders = discover_scans(study)
    threads = max(1, (os.cpu_count() or 1) // n_jobs)
    return [ScanJob(folder=str(f), work=str(w), preset="ci", to_stage="frames", threads=threads)
            for f, w in zip(folders, work_folders(folders, work_root), strict=True)]


def _by_scan(results: list[ScanResult]) -> dict[str, ScanResult]:
    return {r.scan: r for r in results}


def test_discover(study: Path, tmp_path: Path) -> None:
    found = discover_scans(study)
    assert [p.name for p in found] == ["scan_a", "scan_b", "scan_broken"]
    listing = tmp_path / "list.txt"
    listing.write_text(f"# two scans\n{study / 'scan_a'}\n{study / 'scan_b'}\n")
    assert [p.name for p in discover_scans(listing)] == ["scan_a", "scan_b"]


def test_local_pool_then_rerun_skips(study: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    work, results = tmp_path / "work", tmp_path / "results.csv"
    code = main(["batch", str(study), "--jobs", "2", "--work-root", str(work), "--to", "frames",
                 "--preset", "ci", "--results", str(results)])
    assert code != 0                                      # one scan is broken
    rows = _rows(results)
    assert rows["scan_a"]["status"] == "ok" and rows["scan_b"]["status"] == "ok"
    assert rows["scan_broken"]["status"] == "failed"
    err = rows["scan_broken"]["error"]
    assert "video.mp4" in err and "\n" not in err and "fix:" in err
    assert "scan_broken" in capsys.readouterr().err          # the summary table names it
    assert ScanFolder(study / "scan_a", work / "scan_a").done_file("frames").is_file()
    # re-run: the two finished scans are up to date
    code = main(["batch", str(study), "--jobs", "2", "--work-root", str(work), "--to", "frames",
                 "--preset", "ci", "--results", str(results)])
    rows2 = _rows(results)
    assert code != 0
    assert rows2["scan_a"]["status"] == "up to date" and rows2["scan_b"]["status"] == "up to date"
    assert float(rows2["scan_a"]["seconds"]) < float(rows["scan_a"]["seconds"])


def test_dask_local_cluster_gives_identical_results(study: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    local_work, dask_work = tmp_path / "local", tmp_path / "dask"
    local = _by_scan(run_local(_jobs(study, local_work, 1), 1))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        dask = _by_scan(run_dask(_jobs(study, dask_work, 1), cluster.scheduler_address))
    assert any(r.status == "failed" for r in dask.values())
    assert {k: v.status for k, v in local.items()} == {k: v.status for k, v in dask.items()}
    def norm(e: str) -> str:   # ffmpeg prints its context's address
        return re.sub(r"0x[0-9a-f]+", "0x", e)

    assert norm(local["scan_broken"].error) == norm(dask["scan_broken"].error)
    for name in ("scan_a", "scan_b"):
        a_scan = ScanFolder(study / name, local_work / name)
        d_scan = ScanFolder(study / name, dask_work / name)
        a = sorted(p.name for p in a_scan.frames_dir.iterdir())
        b = sorted(p.name for p in d_scan.frames_dir.iterdir())
        assert a == b and len(a) > 10
        assert a_scan.frames_report.read_bytes() == d_scan.frames_report.read_bytes()


def test_collect_measurements(tmp_path: Path) -> None:
    folders = []
    for i, vol in enumerate((850.0, 900.0)):
        scan = tmp_path / f"s{i}"
        scan.mkdir()
        folders.append(scan)
        result = ScanFolder(scan)   # the default work folder, next to the scan
        result.result_dir.mkdir(parents=True)
        write_json(result.result_file("measurements.json"), {
            "volume_ml": vol, "surface_area_cm2": 400.0, "roi_length_mm": 120.0,
            "slices": [{"height_mm": h, "perimeter_mm": 300.0 + i, "area_mm2": 7000.0,
                        "width_ml_mm": 95.0, "width_ap_mm": 90.0} for h in (10.0, 20.0)]})
    out = tmp_path / "all.csv"
    assert collect_measurements(folders, None, out) == 4
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["scan"] for r in rows] == ["s0", "s0", "s1", "s1"]
    assert rows[2]["volume_ml"] == "900.0" and rows[3]["perimeter_mm"] == "301.0"


def test_same_named_scans_in_different_folders_get_their_own_work_folders(tmp_path: Path) -> None:
    a, b = tmp_path / "A" / "scan", tmp_path / "B" / "scan"
    works = work_folders([a, b], tmp_path / "work")
    assert works == [(tmp_path / "work" / "A" / "scan").resolve(),
                     (tmp_path / "work" / "B" / "scan").resolve()]
    assert work_folders([a, b], None) == [a.resolve().parent / "scan.limbscan",
                                          b.resolve().parent / "scan.limbscan"]
    with pytest.raises(InputError, match="would share the work folder"):
        work_folders([a, a], tmp_path / "work")


def test_results_csv_cells_never_start_a_formula(tmp_path: Path) -> None:
    from limbscan.batch import write_results

    hostile = ScanResult(scan="=HYPERLINK(\"http://x\")", folder="+1", work="@w", status="failed",
                         limb_model="-2+3", modality="\tx", error="=cmd|' /C calc'!A0")
    out = tmp_path / "results.csv"
    write_results([hostile], out)
    row = _rows(out)["'=HYPERLINK(\"http://x\")"]
    assert all(not v.startswith(("=", "+", "-", "@", "\t")) for v in row.values())
    assert row["error"] == "'=cmd|' /C calc'!A0" and row["limb_model"] == "'-2+3"
