"""The OpenMVS backend (the paper's path): InterfaceCOLMAP → DensifyPointCloud → ReconstructMesh.

The binaries are found by name in ``$OPENMVS_BIN`` then on ``PATH``. Each run
happens in a fresh folder (DensifyPointCloud silently reuses stale
``depthNNNN.dmap`` files), and every tool's output goes to its own log.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from limbscan.config import PipelineConfig
from limbscan.errors import MissingToolError, StageError
from limbscan.masks.export import export_masks_openmvs
from limbscan.tools import INSTALL_HINTS, find_tool, run_tool

log = logging.getLogger(__name__)

TOOLS = ("InterfaceCOLMAP", "DensifyPointCloud", "ReconstructMesh")


def _extra_dirs() -> list[Path]:
    env = os.environ.get("OPENMVS_BIN")
    return [Path(env)] if env else []


def find_openmvs(required: bool = True) -> dict[str, Path] | None:
    """Paths of the three OpenMVS programs, or ``None`` when any is absent (and not required)."""
    found: dict[str, Path] = {}
    for name in TOOLS:
        path = find_tool(name, _extra_dirs(), required=False)
        if path is None:
            if required:
                raise MissingToolError(f"dense.backend is 'openmvs' but '{name}' was not found "
                                       "on PATH or in $OPENMVS_BIN", INSTALL_HINTS[name])
            return None
        found[name] = path
    return found


def choose_backend(requested: str, openmvs_available: bool) -> str:
    """``auto`` → OpenMVS when its binaries are present, else the built-in backend."""
    if requested == "builtin":
        return "builtin"
    if requested == "openmvs":
        if not openmvs_available:
            raise MissingToolError("dense.backend is 'openmvs' but the OpenMVS programs "
                                   f"({', '.join(TOOLS)}) were not found on PATH or in $OPENMVS_BIN",
                                   INSTALL_HINTS["DensifyPointCloud"])
        return "openmvs"
    if requested == "auto":
        return "openmvs" if openmvs_available else "builtin"
    raise StageError("dense", f"unknown dense.backend '{requested}'", "use auto, builtin or openmvs")


def tool_version(path: Path) -> str:
    """The version OpenMVS prints in its banner (e.g. ``v2.3.0``), or ``unknown``."""
    try:
        proc = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=30,
                              check=False)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    m = re.search(r"v(\d+\.\d+(?:\.\d+)?)", proc.stdout + proc.stderr)
    return m.group(1) if m else "unknown"


@dataclass(frozen=True)
class OpenMVSJob:
    """Folders and settings of one OpenMVS run."""

    work: Path
    """Fresh folder: colmap/ (sparse/ + images/), masks/, the .mvs scenes and meshes."""
    resolution_level: int = 1
    max_resolution: int = 2560
    threads: int = 1

    @property
    def colmap_dir(self) -> Path:
        return self.work / "colmap"

    @property
    def images_dir(self) -> Path:
        return self.colmap_dir / "images"

    @property
    def masks_dir(self) -> Path:
        return self.work / "masks"

    @property
    def scene(self) -> Path:
        return self.work / "scene.mvs"

    @property
    def dense_scene(self) -> Path:
        return self.work / "scene_dense.mvs"

    @property
    def dense_points(self) -> Path:
        return self.work / "scene_dense.ply"

    @property
    def mesh_scene(self) -> Path:
        return self.work / "scene_dense_mesh.mvs"

    @property
    def mesh(self) -> Path:
        return self.work / "scene_dense_mesh.ply"


def interface_command(tool: Path, job: OpenMVSJob) -> list[str]:
    return [str(tool), "-i", str(job.colmap_dir), "-o", str(job.scene),
            "--image-folder", str(job.images_dir), "-w", str(job.work)]


def densify_command(tool: Path, job: OpenMVSJob) -> list[str]:
    return [str(tool), "-i", str(job.scene), "-o", str(job.dense_scene), "-w", str(job.work),
            "--resolution-level", str(job.resolution_level),
            "--max-resolution", str(job.max_resolution),
            "--mask-path", str(job.masks_dir), "--ignore-mask-label", "0",
            "--max-threads", str(job.threads)]


def mesh_command(tool: Path, job: OpenMVSJob) -> list[str]:
    return [str(tool), "-i", str(job.dense_scene), "-o", str(job.mesh_scene), "-w", str(job.work),
            "--max-threads", str(job.threads)]


def prepare(job: OpenMVSJob, model_dir: Path, images_dir: Path, masks_dir: Path) -> None:
    """Lay out a fresh OpenMVS work folder from the COLMAP model, images and masks."""
    import pycolmap

    if job.work.exists():
        shutil.rmtree(job.work)
    (job.colmap_dir / "sparse").mkdir(parents=True)
    rec = pycolmap.Reconstruction(str(model_dir))
    rec.write_text(str(job.colmap_dir / "sparse"))
    job.images_dir.mkdir()
    for img in rec.images.values():
        src = images_dir / img.name
        dst = job.images_dir / img.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    export_masks_openmvs(masks_dir, job.masks_dir)


def run_openmvs(job: OpenMVSJob, tools: dict[str, Path], tool_log: Callable[[str], Path]
                ) -> dict[str, str]:
    """Run the three programs, each logging to ``tool_log(name)``; return their versions.
    Raises ToolError with the log's last lines."""
    versions = {name: tool_version(path) for name, path in tools.items()}
    run_tool(interface_command(tools["InterfaceCOLMAP"], job), tool_log("InterfaceCOLMAP"),
             cwd=job.work)
    run_tool(densify_command(tools["DensifyPointCloud"], job), tool_log("DensifyPointCloud"),
             cwd=job.work)
    run_tool(mesh_command(tools["ReconstructMesh"], job), tool_log("ReconstructMesh"),
             cwd=job.work)
    for out in (job.dense_points, job.mesh):
        if not out.is_file():
            raise StageError("dense", f"OpenMVS finished without writing {out}",
                             f"see the OpenMVS logs in {tool_log('ReconstructMesh').parent}")
    return versions


def fingerprint(config: PipelineConfig) -> dict[str, Any]:
    """What the dense stage's output depends on outside the config and the Python packages:
    the backend ``auto`` resolves to and, for OpenMVS, each binary's version and size (so
    installing, removing or rebuilding OpenMVS re-runs the stage)."""
    tools = find_openmvs(required=False)
    backend = choose_backend(config.dense.backend, tools is not None)
    out: dict[str, Any] = {"backend": backend}
    if backend == "openmvs" and tools is not None:
        out["openmvs"] = {name: {"version": tool_version(path), "bytes": path.stat().st_size}
                          for name, path in sorted(tools.items())}
    return out
