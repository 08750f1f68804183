"""The OpenMVS backend: where its programs are found, its part of the dense stage's hash, and,
whenever the real OpenMVS 2.3 programs are found (``scripts/build_openmvs.sh`` builds them
into the cache folder), the real programs: their version, a failing run as a one-line error
naming its log, and the backend end to end on the ``ci`` synthetic scan."""

from __future__ import annotations

import json
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

from limbscan.config import build_config
from limbscan.dense import openmvs
from limbscan.errors import ToolError
from limbscan.pipeline import compare_with_truth, run_scan

REAL = openmvs.find_openmvs(required=False)
NEEDS_REAL = pytest.mark.skipif(
    REAL is None, reason="OpenMVS 2.3 programs not found in $OPENMVS_BIN, on PATH or in "
                         f"{openmvs.cache_bin()}: build them with scripts/build_openmvs.sh")

BANNER = "echo 'OpenMVS x64 v2.3.0'"


def _fake(folder: Path, names: tuple[str, ...] = openmvs.TOOLS, body: str = BANNER) -> Path:
    """Stand-ins that print OpenMVS's banner and, as OpenMVS does, drop a log file into
    their working folder."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        p = folder / name
        p.write_text(f"#!/bin/sh\n{body}\necho log > {name}-1.log\n")
        p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return folder


@pytest.fixture
def isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """No OpenMVS anywhere: empty PATH, no OPENMVS_BIN, an empty cache folder."""
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("OPENMVS_BIN", raising=False)
    monkeypatch.setenv("LIMBSCAN_CACHE", str(tmp_path / "cache"))
    return tmp_path


def test_search_order(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert openmvs.locate_openmvs() is None and openmvs.find_openmvs(required=False) is None
    cache = _fake(openmvs.cache_bin())
    assert cache == isolated / "cache" / "openmvs" / "2.3.0" / "bin"
    assert openmvs.locate_openmvs() == (cache, "cache")
    # a PATH folder with only some of the programs is passed over: all three from one folder
    partial = _fake(isolated / "partial", ("DensifyPointCloud",))
    on_path = _fake(isolated / "onpath")
    monkeypatch.setenv("PATH", f"{partial}:{on_path}")
    assert openmvs.locate_openmvs() == (on_path, "PATH")
    found = openmvs.find_openmvs(required=True)
    assert found == {name: on_path / name for name in openmvs.TOOLS}
    env = _fake(isolated / "env")
    monkeypatch.setenv("OPENMVS_BIN", str(env))
    assert openmvs.locate_openmvs() == (env, "OPENMVS_BIN")


def test_auto_does_not_take_the_cache_build(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _fake(openmvs.cache_bin())
    available = openmvs.find_openmvs(required=False) is not None
    assert available
    assert openmvs.choose_backend("auto", available) == "builtin"
    assert openmvs.choose_backend("openmvs", available) == "openmvs"
    monkeypatch.setenv("OPENMVS_BIN", str(_fake(isolated / "env")))
    assert openmvs.choose_backend("auto", True) == "openmvs"


def test_version_probe_leaves_no_files(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    tools = _fake(isolated / "bin")
    work = isolated / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    assert openmvs.tool_version(tools / "DensifyPointCloud") == "2.3.0"
    assert list(work.iterdir()) == []


def test_fingerprint_follows_the_binaries(isolated: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = build_config("ci", scan_overrides={"dense": {"backend": "openmvs"}})
    auto = build_config("ci")
    bin_dir = _fake(isolated / "bin")
    monkeypatch.setenv("OPENMVS_BIN", str(bin_dir))
    first = openmvs.fingerprint(config)
    assert first["backend"] == "openmvs"
    assert {v["version"] for v in first["openmvs"].values()} == {"2.3.0"}
    assert openmvs.fingerprint(config) == first
    assert openmvs.fingerprint(auto) == first          # auto takes an OPENMVS_BIN install
    # a rebuild at the same version and size (one byte differs) changes the hash
    _fake(bin_dir, ("ReconstructMesh",), BANNER.replace("x64", "x65"))
    second = openmvs.fingerprint(config)
    assert second["openmvs"]["ReconstructMesh"]["version"] == "2.3.0"
    assert second["openmvs"]["ReconstructMesh"]["sha256"] != first["openmvs"]["ReconstructMesh"]["sha256"]
    assert second["openmvs"]["DensifyPointCloud"] == first["openmvs"]["DensifyPointCloud"]
    monkeypatch.delenv("OPENMVS_BIN")
    assert openmvs.fingerprint(auto) == {"backend": "builtin"}


# ------------------------------------------------------------------ the real programs
@NEEDS_REAL
def test_real_programs_report_their_version(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert REAL is not None
    monkeypatch.chdir(tmp_path)
    for path in (*REAL.values(), REAL["DensifyPointCloud"].parent / "RefineMesh"):
        assert openmvs.tool_version(path) == openmvs.VERSION, path
    assert list(tmp_path.iterdir()) == []             # their log files went elsewhere


@NEEDS_REAL
def test_failing_tool_is_one_line_naming_its_log(tmp_path: Path) -> None:
    """A COLMAP model whose camera is not PINHOLE: InterfaceCOLMAP fails."""
    assert REAL is not None
    job = openmvs.OpenMVSJob(tmp_path / "mvs")
    sparse = job.colmap_dir / "sparse"
    sparse.mkdir(parents=True)
    job.images_dir.mkdir()
    (sparse / "cameras.txt").write_text("1 SIMPLE_RADIAL 640 480 500 320 240 0.1\n")
    (sparse / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (sparse / "points3D.txt").write_text("")
    logs = tmp_path / "logs"
    with pytest.raises(ToolError) as err:
        openmvs.run_openmvs(job, REAL, lambda tool: logs / f"{tool}.log")
    line = err.value.one_line()
    assert "\n" not in line
    assert err.value.tool == "InterfaceCOLMAP" and str(logs / "InterfaceCOLMAP.log") in line
    assert (logs / "InterfaceCOLMAP.log").is_file()
    assert "dense.backend: builtin" in line and "PINHOLE" in line  # its error, not its footer


@NEEDS_REAL
@pytest.mark.slow
def test_openmvs_backend_on_the_ci_scan(synth_scan: Callable[..., Path], tmp_path: Path) -> None:
    """All seven stages on the ci scan, stage E by OpenMVS. Slow: OpenMVS scales no image
    below its --min-resolution of 640 px, so any openmvs_resolution_level densifies the
    960x540 frames at full size (2026-12-18, 2 cores at a load average of 9-15 from other
    jobs: dense 1688 s, the whole test 2724 s)."""
    scan = synth_scan("tt-conical", "ci", 0)
    result = run_scan(scan, tmp_path / "work", preset="ci", overrides={"dense": {"backend": "openmvs"}})
    assert [o.status for o in result.outcomes] == ["ran"] * 7
    report = json.loads(result.folder.report_file("dense").read_text())
    assert report["backend"] == "openmvs"
    assert set(report["versions"].values()) == {openmvs.VERSION}
    assert report["mesh_faces"] > 1000
    m = compare_with_truth(result).to_json()["figures"]
    # Measured on this scan (same run): RMSE 0.096 mm, Hausdorff 0.42 mm, VErel +0.06 %,
    # MAE 0.84 deg (the built-in backend: 0.14 mm, 0.80 mm, tests/test_e2e.py). Held to about
    # twice that, VErel to the clinical 1 %.
    assert m["rmse_mm"] <= 0.2
    assert m["hausdorff_mm"] <= 1.0
    assert abs(m["volume_error_pct"]) <= 1.0
