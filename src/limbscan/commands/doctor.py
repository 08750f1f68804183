"""``limbscan doctor``: which external programs, libraries and model files limbscan finds.

Each check reports found/missing, the version and location, what it is for, whether the
chosen preset needs it, and the fix. Exit 0 when everything the preset needs is present,
3 (as for a missing tool) otherwise. Nothing is installed or downloaded.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

from limbscan.errors import MissingToolError

DEFAULT_PRESET = "video"
"""The preset ``limbscan run`` picks for a video scan (a photo scan gets ``photo``, which
needs the same tools)."""


@dataclass
class Check:
    name: str
    kind: str
    """program, package, model or system"""
    found: bool
    needed: bool
    purpose: str
    version: str = ""
    location: str = ""
    fix: str = ""


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "doctor", parents=[common], help="check the external tools and libraries limbscan uses",
        description="List the programs (ffmpeg, OpenMVS, chromium), Python packages (pycolmap, "
                    "onnxruntime, OpenCV, Open3D, PyMeshLab, ...), the segmentation model and "
                    "headless OpenGL, found or missing, with versions, locations and the fix "
                    "for each missing one. Exits 0 when everything the preset needs is present.")
    p.add_argument("--preset", default=DEFAULT_PRESET,
                   help=f"judge what this preset needs (default {DEFAULT_PRESET}, the preset of "
                        "a video scan); e.g. a preset with dense.backend: openmvs needs OpenMVS")
    p.add_argument("--config", type=Path, default=None,
                   help="a YAML file of overrides, as for 'limbscan run --config' "
                        "(e.g. configs/openmvs.yaml makes OpenMVS needed)")
    p.add_argument("--json", action="store_true", help="print the checks as JSON")
    p.set_defaults(func=main)


def _run(argv: list[str], timeout: float = 30) -> str:
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return proc.stdout + proc.stderr


def _first_line(text: str, limit: int = 80) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0][:limit] if lines else ""


def check_ffmpeg(name: str, needed: bool, purpose: str) -> Check:
    from limbscan.tools import INSTALL_HINTS, find_tool

    path = find_tool(name, required=False)
    if path is None:
        return Check(name, "program", False, needed, purpose,
                     fix=INSTALL_HINTS.get(name, f"install {name}"))
    m = re.search(r"version (\S+)", _run([str(path), "-version"]))
    return Check(name, "program", True, needed, purpose, m.group(1) if m else "unknown", str(path))


def check_package(dist: str, module: str, needed: bool, purpose: str,
                  probe: Callable[[object], str] | None = None) -> Check:
    """A Python package: installed (its distribution's version) and importable."""
    fix = f"pip install '{dist}' into limbscan's environment (scripts/setup.sh installs it)"
    try:
        version = metadata.version(dist)
    except metadata.PackageNotFoundError:
        return Check(module, "package", False, needed, purpose, fix=fix)
    try:
        mod = __import__(module)
        extra = probe(mod) if probe else ""
    except Exception as exc:  # an installed package that does not load is as good as absent
        return Check(module, "package", False, needed, purpose, version,
                     fix=f"{module} does not load ({' '.join(str(exc).split())[:120]}): "
                         f"reinstall it with pip install --force-reinstall '{dist}'")
    location = str(Path(getattr(mod, "__file__", "") or "").parent)
    return Check(module, "package", True, needed, purpose,
                 f"{version}{f' ({extra})' if extra else ''}", location)


def _colmap(mod: object) -> str:
    cuda = "CUDA" if getattr(mod, "has_cuda", False) else "CPU"
    return f"{getattr(mod, 'COLMAP_version', 'COLMAP ?')}, {cuda}"


def _aruco(mod: object) -> str:
    if not hasattr(mod, "aruco"):
        raise RuntimeError("cv2 has no aruco module (opencv-python without contrib shadows it)")
    return "aruco"


def check_model(name: str, needed: bool) -> Check:
    from limbscan.masks.onnx import OnnxSegmenter, model_path

    purpose = "masks: the segmentation model (masks.model)"
    try:
        path = model_path(name)
        seg = OnnxSegmenter(path)
    except MissingToolError as exc:
        return Check(name, "model", False, needed, purpose, fix=exc.hint or "")
    except Exception as exc:  # onnxruntime absent or the file unreadable
        return Check(name, "model", False, needed, purpose,
                     fix=f"{' '.join(str(exc).split())[:160]}: re-run scripts/fetch_models.sh")
    shape = "x".join(str(d) for d in seg.session.get_inputs()[0].shape)
    return Check(name, "model", True, needed, purpose, f"input {shape}",
                 f"{path} ({path.stat().st_size / 1e6:.1f} MB)")


def check_openmvs(needed: bool) -> list[Check]:
    from limbscan.dense import openmvs
    from limbscan.tools import INSTALL_HINTS

    located = openmvs.locate_openmvs()
    folder, source = located if located else (None, "")
    stamp = openmvs.build_stamp(folder) if folder else None
    checks = []
    for name in (*openmvs.TOOLS, "RefineMesh"):
        path = folder / name if folder is not None else None
        if path is None or not path.is_file():
            path = next((d / name for _, d in openmvs.search_dirs() if (d / name).is_file()), None)
        optional = name == "RefineMesh"
        purpose = ("dense: mesh refinement (optional)" if optional else
                   "dense.backend openmvs; auto takes it from OPENMVS_BIN or PATH only")
        if path is None:
            checks.append(Check(name, "program", False, needed and not optional, purpose,
                                fix=INSTALL_HINTS.get(name, "scripts/build_openmvs.sh")))
            continue
        where = f"{path} ({source}{f', build {stamp}' if stamp else ''})" if source else str(path)
        checks.append(Check(name, "program", True, needed and not optional, purpose,
                            openmvs.tool_version(path), where))
    if located is None and any(c.found for c in checks[:3]):
        for c in checks[:3]:
            c.fix = c.fix or "the three programs must be in one folder"
    return checks


def check_chromium() -> Check:
    purpose = "report tests: open the HTML report in a headless browser"
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        return Check("chromium", "program", False, False, purpose,
                     fix="apt-get install -y chromium (scripts/setup.sh does this)")
    m = re.search(r"(\d+\.\d+\.\d+\.\d+)", _run([path, "--version"]))
    return Check("chromium", "program", True, False, purpose, m.group(1) if m else "unknown", path)


_EGL_PROBE = ("import moderngl; c = moderngl.create_standalone_context(backend='egl'); "
              "print(c.info['GL_RENDERER'], '|', c.info['GL_VERSION']); c.release()")


def check_egl() -> Check:
    """Headless OpenGL for ``limbscan synth``, probed in a child process (a broken driver
    may crash the process that opens it)."""
    purpose = "synth: headless OpenGL rendering (EGL)"
    out = _run([sys.executable, "-c", _EGL_PROBE], timeout=60)
    line = next((ln for ln in out.splitlines() if "|" in ln), "")
    if not line:
        return Check("EGL", "system", False, False, purpose,
                     fix="apt-get install -y libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri "
                         f"(scripts/setup.sh does this); error: {_first_line(out, 120)}")
    renderer, _, version = line.partition("|")
    return Check("EGL", "system", True, False, purpose, version.strip(), renderer.strip())


def dense_backend(requested: str) -> str:
    """The backend the dense stage will run, or why it cannot."""
    from limbscan.dense import openmvs
    from limbscan.errors import LimbscanError

    try:
        return openmvs.choose_backend(requested, openmvs.find_openmvs(required=False) is not None)
    except LimbscanError as exc:
        return f"none ({exc.message})"


def run_checks(preset: str, config_file: Path | None = None) -> tuple[list[Check], str]:
    """The checks, and what dense.backend resolves to."""
    from limbscan.config import build_config

    cfg = build_config(preset, config_file=config_file)
    onnx = cfg.masks.backend == "onnx"
    backend = f"dense.backend '{cfg.dense.backend}' runs: {dense_backend(cfg.dense.backend)}"
    return [
        check_ffmpeg("ffmpeg", True, "frames: decode the video"),
        check_ffmpeg("ffprobe", False, "frames: read the video's metadata (PyAV does without)"),
        check_package("pycolmap", "pycolmap", True, "sfm: COLMAP structure-from-motion", _colmap),
        check_package("opencv-contrib-python-headless", "cv2", True,
                      "markers, frames, masks: OpenCV with ArUco", _aruco),
        check_package("av", "av", True, "frames: video decoding and metadata (PyAV)"),
        check_package("onnxruntime", "onnxruntime", onnx, "masks: run the segmentation model"),
        check_model(cfg.masks.model, onnx),
        check_package("open3d-cpu", "open3d", True, "dense: built-in backend (fusion, meshing)"),
        check_package("pymeshlab", "pymeshlab", True, "smooth: clean-up and smoothing"),
        check_package("trimesh", "trimesh", True, "dense, smooth, measure: mesh handling"),
        *check_openmvs(cfg.dense.backend == "openmvs"),
        check_package("moderngl", "moderngl", False, "synth: OpenGL rendering"),
        check_egl(),
        check_chromium(),
    ], backend


def main(args: argparse.Namespace) -> int:
    checks, backend = run_checks(args.preset, args.config)
    missing = [c for c in checks if c.needed and not c.found]
    if args.json:
        print(json.dumps({"preset": args.preset, "ok": not missing, "dense": backend,
                          "checks": [asdict(c) for c in checks]}, indent=2))
        return 3 if missing else 0
    width = max(len(c.name) for c in checks)
    what = f"'{args.preset}' preset" + (f" with {args.config}" if args.config else "")
    print(f"limbscan doctor: what the {what} needs (needed) and what else "
          "limbscan can use (optional)")
    for c in checks:
        status = "ok" if c.found else ("MISSING" if c.needed else "absent")
        need = "needed  " if c.needed else "optional"
        text = f"  {status:<7} {need} {c.name:<{width}}  "
        text += f"{c.version}  {c.location}  [{c.purpose}]" if c.found else \
            f"[{c.purpose}] -- fix: {c.fix}"
        print(text)
    print(f"  {backend}")
    if missing:
        print(f"limbscan doctor: {len(missing)} needed item(s) missing: "
              f"{', '.join(c.name for c in missing)}", file=sys.stderr)
        return 3
    print("limbscan doctor: everything the preset needs is present")
    return 0
