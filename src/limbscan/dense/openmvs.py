"""The OpenMVS backend (the paper's path): InterfaceCOLMAP → DensifyPointCloud → ReconstructMesh.

The three programs are taken from the first folder holding all of them, searched in
this order: ``$OPENMVS_BIN``, the folders on ``PATH``, then the cache folder that
``scripts/build_openmvs.sh`` builds into (``<cache>/openmvs/2.3.0/bin``, see
:func:`limbscan.tools.cache_dir`). ``dense.backend: auto`` takes OpenMVS only from the
first two (an explicit install), ``openmvs`` from any. Each run happens in a fresh folder
(DensifyPointCloud silently reuses stale ``depthNNNN.dmap`` files), and every tool's
output goes to its own log.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from limbscan.config import PipelineConfig
from limbscan.errors import MissingToolError, StageError, ToolError
from limbscan.masks.export import export_masks_openmvs
from limbscan.tools import INSTALL_HINTS, cache_dir, run_tool, tail

log = logging.getLogger(__name__)

TOOLS = ("InterfaceCOLMAP", "DensifyPointCloud", "ReconstructMesh")
VERSION = "2.3.0"
"""The OpenMVS release the paper used and ``scripts/build_openmvs.sh`` builds."""


def cache_bin() -> Path:
    """Where ``scripts/build_openmvs.sh`` puts the programs."""
    return cache_dir() / "openmvs" / VERSION / "bin"


def search_dirs() -> list[tuple[str, Path]]:
    """The folders looked in, in order, each with where it came from."""
    dirs: list[tuple[str, Path]] = []
    env = os.environ.get("OPENMVS_BIN")
    if env:
        dirs.append(("OPENMVS_BIN", Path(env).expanduser()))
    dirs += [("PATH", Path(p)) for p in os.environ.get("PATH", "").split(os.pathsep) if p]
    dirs.append(("cache", cache_bin()))
    return dirs


def _runnable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def locate_openmvs() -> tuple[Path, str] | None:
    """The first folder holding all of :data:`TOOLS`, and its source (``OPENMVS_BIN``,
    ``PATH`` or ``cache``); ``None`` when there is none."""
    for source, folder in search_dirs():
        if all(_runnable(folder / name) for name in TOOLS):
            return folder, source
    return None


def find_openmvs(required: bool = True) -> dict[str, Path] | None:
    """Paths of the three OpenMVS programs (all from one folder), or ``None`` when no
    folder holds them all (and they are not required)."""
    found = locate_openmvs()
    if found is None:
        if required:
            raise MissingToolError(
                f"dense.backend is 'openmvs' but no folder holds all of {', '.join(TOOLS)} "
                f"(looked in $OPENMVS_BIN, on PATH and in {cache_bin()})",
                INSTALL_HINTS["DensifyPointCloud"])
        return None
    return {name: found[0] / name for name in TOOLS}


def auto_uses_openmvs() -> bool:
    """Whether ``auto`` may take the OpenMVS that was found: not when it is only the cache
    build of scripts/build_openmvs.sh. Building OpenMVS (e.g. for the ``paper`` preset or a
    benchmark) must not make every default run take its ~30x longer dense stage; an
    install the user put in ``$OPENMVS_BIN`` or on ``PATH`` is taken."""
    found = locate_openmvs()
    return found is None or found[1] != "cache"


def choose_backend(requested: str, openmvs_available: bool) -> str:
    """``auto`` → OpenMVS when its binaries are in ``$OPENMVS_BIN`` or on ``PATH`` (see
    :func:`auto_uses_openmvs`), else the built-in backend; ``openmvs`` also takes the cache
    build."""
    if requested == "builtin":
        return "builtin"
    if requested == "openmvs":
        if not openmvs_available:
            raise MissingToolError("dense.backend is 'openmvs' but the OpenMVS programs "
                                   f"({', '.join(TOOLS)}) were not found in $OPENMVS_BIN, on PATH "
                                   f"or in {cache_bin()}",
                                   INSTALL_HINTS["DensifyPointCloud"])
        return "openmvs"
    if requested == "auto":
        return "openmvs" if openmvs_available and auto_uses_openmvs() else "builtin"
    raise StageError("dense", f"unknown dense.backend '{requested}'", "use auto, builtin or openmvs")


def tool_version(path: Path) -> str:
    """The version OpenMVS prints in its banner (e.g. ``2.3.0``), or ``unknown``. Run in a
    scratch folder: each OpenMVS program writes a log file into its working folder."""
    try:
        with tempfile.TemporaryDirectory(prefix="openmvs-version-") as scratch:
            proc = subprocess.run([str(path), "--help"], capture_output=True, text=True,
                                  timeout=30, check=False, cwd=scratch)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    m = re.search(r"OpenMVS\b.*?v(\d+\.\d+(?:\.\d+)?)", proc.stdout + proc.stderr)
    if m is None:
        m = re.search(r"v(\d+\.\d+(?:\.\d+)?)", proc.stdout + proc.stderr)
    return m.group(1) if m else "unknown"


_DIGESTS: dict[tuple[str, int, int], str] = {}


def file_digest(path: Path) -> str:
    """SHA-256 of a program (remembered per path, size and mtime within a process), so a
    rebuilt or replaced binary changes the dense stage's hash even at the same version."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def build_stamp(folder: Path) -> str | None:
    """The ``key:`` line of the STAMP that scripts/build_openmvs.sh writes beside ``bin/``."""
    try:
        text = (folder.parent / "STAMP").read_text(errors="replace")
    except OSError:
        return None
    m = re.search(r"^key: (\S+)", text, re.MULTILINE)
    return m.group(1) if m else None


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
    steps = (("InterfaceCOLMAP", interface_command), ("DensifyPointCloud", densify_command),
             ("ReconstructMesh", mesh_command))
    for name, command in steps:
        try:
            run_tool(command(tools[name], job), tool_log(name), cwd=job.work)
        except ToolError as exc:
            # OpenMVS ends its log with memory statistics: quote its last error line instead
            errors = [ln for ln in tail(tool_log(name), 400) if re.search(r"\berror\b", ln, re.I)]
            raise ToolError(name, exc.returncode, exc.log_path, errors[-1:] or exc.last_lines,
                            exc.hint or f"read {exc.log_path} (OpenMVS's own logs are in "
                                        f"{job.work}); or set dense.backend: builtin") from exc
    for out in (job.dense_points, job.mesh):
        if not out.is_file():
            raise StageError("dense", f"OpenMVS finished without writing {out}",
                             f"see the OpenMVS logs in {tool_log('ReconstructMesh').parent}")
    return versions


def fingerprint(config: PipelineConfig) -> dict[str, Any]:
    """What the dense stage's output depends on outside the config and the Python packages:
    the backend ``auto`` resolves to and, for OpenMVS, each program's version and SHA-256
    (so installing, removing, rebuilding or replacing OpenMVS re-runs the stage)."""
    tools = find_openmvs(required=False)
    backend = choose_backend(config.dense.backend, tools is not None)
    out: dict[str, Any] = {"backend": backend}
    if backend == "openmvs" and tools is not None:
        out["openmvs"] = {name: {"version": tool_version(path), "sha256": file_digest(path)}
                          for name, path in sorted(tools.items())}
    return out
