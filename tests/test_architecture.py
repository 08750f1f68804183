"""The codebase's shape: imports point down, the folder objects own every file name, stage
adapters stay thin, and the wheel works outside the checkout."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import venv
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "limbscan"
BIN = Path(sys.executable).parent


def _python_files(*tops: str) -> list[Path]:
    return sorted(p for top in tops for p in (ROOT / top).rglob("*.py"))


def test_imports_point_down() -> None:
    # the import-linter contract in pyproject.toml: cli -> commands -> batch -> pipeline ->
    # report/runner -> stages -> stage libraries -> scanfolder -> foundation
    proc = subprocess.run([str(BIN / "lint-imports")], cwd=ROOT, capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_only_the_folder_objects_spell_folder_names() -> None:
    # the numbered stage folders and the ground truth folder are named by ScanFolder
    # and InputFolder alone; everything else asks them
    pattern = re.compile('"0[1-7]_|"ground' + '_truth"')
    owners = {SRC / "scanfolder.py", SRC / "inputs.py"}
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in _python_files("src", "tests", "scripts")
            if p not in owners
            for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
            if pattern.search(line)]
    assert hits == []


def test_stage_adapters_are_thin_and_modules_small() -> None:
    adapters = {p.name: len(p.read_text().splitlines()) for p in (SRC / "stages").glob("*.py")}
    assert max(adapters.values()) <= 170, adapters
    big = {str(p.relative_to(SRC)): n for p in SRC.rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 650}
    assert big == {}


def test_nothing_calls_the_cli_with_argv_lists_outside_cli_tests() -> None:
    # demo and the benchmark scripts use the library (run_scan, synthesize, compare_files)
    calls = re.compile(r"\b(cli|main)\(\[")
    hits = [str(p.relative_to(ROOT)) for p in _python_files("src", "scripts")
            if calls.search(p.read_text(encoding="utf-8"))]
    assert hits == []


def test_wheel_runs_a_stage_outside_the_checkout(tmp_path: Path,
                                                 synth_scan: Callable[..., Path]) -> None:
    # the presets ship inside the package: a wheel installed into a fresh environment runs
    # from another working directory (the dependencies come from this environment)
    scan = synth_scan("tt-conical", "ci", 0)
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(dist), str(ROOT)], check=True,
                   capture_output=True)
    wheel = next(dist.glob("limbscan-*.whl"))
    env_dir = tmp_path / "env"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    site = next((env_dir / "lib").glob("python3*/site-packages"))
    deps = next(p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir())
    (site / "deps.pth").write_text(deps + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(env_dir / "bin" / "python"),
                    "install", "-q", "--no-deps", str(wheel)], check=True, capture_output=True)
    work = tmp_path / "work"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LIMBSCAN_CONFIG_DIR")}
    proc = subprocess.run([str(env_dir / "bin" / "limbscan"), "run", str(scan), "--work",
                           str(work), "--preset", "ci", "--to", "markers"], cwd=elsewhere,
                          env=env, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    where = subprocess.run([str(env_dir / "bin" / "python"), "-c",
                            "import limbscan.config as c; print(c.preset_dir())"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, check=True)
    assert str(env_dir) in where.stdout          # the wheel's presets, not the checkout's
    done = subprocess.run([str(env_dir / "bin" / "python"), "-c",
                           "import sys; from limbscan.scanfolder import ScanFolder; "
                           "s = ScanFolder(sys.argv[1], sys.argv[2]); "
                           "print(s.done_file('markers').is_file(), s.marker_map.is_file())",
                           str(scan), str(work)], cwd=elsewhere, env=env, capture_output=True,
                          text=True, check=True)
    assert done.stdout.split() == ["True", "True"]


@pytest.mark.parametrize("name", ["video", "photo", "fullframe", "fast", "ci"])
def test_every_preset_loads_with_every_example_overlay(name: str) -> None:
    from limbscan.config import build_config

    for overlay in sorted((ROOT / "configs").glob("*.yaml")):
        build_config(name, config_file=overlay)
