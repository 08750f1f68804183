"""``limbscan doctor``: the external tools found or missing, judged by what a preset needs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from limbscan.cli import main

REPO = Path(__file__).resolve().parents[1]


def _doctor(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict[str, Any]]:
    code = main(["doctor", "--json", *args])
    report = json.loads(capsys.readouterr().out)
    return code, report


def test_doctor_reports_what_the_default_preset_needs(capsys: pytest.CaptureFixture[str]) -> None:
    code, report = _doctor(capsys)
    checks = {c["name"]: c for c in report["checks"]}
    assert {"ffmpeg", "ffprobe", "pycolmap", "cv2", "onnxruntime", "u2netp", "open3d", "pymeshlab",
            "InterfaceCOLMAP", "DensifyPointCloud", "ReconstructMesh", "RefineMesh", "EGL",
            "chromium"} <= set(checks)
    # the test environment has what the default preset needs
    assert code == 0 and report["ok"] and report["preset"] == "video"
    for name in ("ffmpeg", "pycolmap", "onnxruntime", "u2netp", "open3d", "pymeshlab"):
        assert checks[name]["needed"] and checks[name]["found"] and checks[name]["version"], name
    assert checks["pycolmap"]["version"].startswith("4.")
    assert Path(checks["ffmpeg"]["location"]).is_file()
    assert not checks["DensifyPointCloud"]["needed"]  # auto falls back to the built-in backend


def test_missing_needed_tools_fail_with_a_fix(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    monkeypatch.delenv("OPENMVS_BIN", raising=False)
    monkeypatch.setenv("LIMBSCAN_CACHE", str(tmp_path / "no-cache"))
    monkeypatch.setenv("LIMBSCAN_MODELS", str(tmp_path / "no-models"))
    code, report = _doctor(capsys, "--config", str(REPO / "configs" / "openmvs.yaml"))
    checks = {c["name"]: c for c in report["checks"]}
    assert code == 3 and not report["ok"]
    for name in ("DensifyPointCloud", "u2netp"):
        assert checks[name]["needed"] and not checks[name]["found"], name
    assert "build_openmvs.sh" in checks["DensifyPointCloud"]["fix"]
    assert "fetch_models.sh" in checks["u2netp"]["fix"]
    assert not checks["RefineMesh"]["needed"]
    # the text form names what is missing; GrabCut masks need no model file
    grabcut = tmp_path / "grabcut.yaml"
    grabcut.write_text("masks:\n  backend: grabcut\n")
    assert main(["doctor", "--config", str(grabcut)]) == 0
    out = capsys.readouterr().out
    assert "absent" in out and "u2netp" in out and "MISSING" not in out
