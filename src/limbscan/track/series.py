"""The scans of a series: ``PATH@DATE[,doff=MIN][,ply=N][,label=TEXT]`` arguments, each a
work folder, a scan folder with its default work folder beside it, or a mesh file."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import trimesh

from limbscan.errors import InputError
from limbscan.meshio import MESH_SUFFIXES
from limbscan.scanfolder import RESULT_MESHES, ScanFolder, default_work_dir

SPEC_HINT = "write each scan as PATH@YYYY-MM-DD (optionally ,doff=MIN,ply=N,label=TEXT)"


@dataclass(frozen=True)
class ScanSpec:
    """One scan of the series as given on the command line."""

    path: Path
    date: datetime
    minutes_since_doffing: float | None = None
    """Minutes between taking the socket off and the scan."""
    sock_ply: float | None = None
    """Sock ply the patient wore before the scan."""
    label: str = ""
    text: str = ""
    """The argument as given (for error messages)."""

    @property
    def date_text(self) -> str:
        d = self.date
        return d.date().isoformat() if (d.hour, d.minute, d.second) == (0, 0, 0) \
            else d.isoformat(timespec="minutes")


@dataclass
class Scan:
    """A loaded scan of the series."""

    spec: ScanSpec
    label: str
    mesh: trimesh.Trimesh
    """The limb mesh in its own coordinates (mm)."""
    source: Path
    """The mesh file read."""
    work_dir: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)
    """From the work folder's published measurements: ``subject``, ``limb``, ``roi_spec``."""


def _number(key: str, value: str, text: str, lo: float, hi: float) -> float:
    try:
        x = float(value)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and lo <= x <= hi):
        raise InputError(f"scan '{text}': {key}={value} is not a number from {lo:g} to {hi:g}",
                         SPEC_HINT)
    return x


def parse_date(value: str, text: str) -> datetime:
    """An ISO 8601 date or date-time (``2026-01-05``, ``2026-01-05T09:30``)."""
    try:
        d = datetime.fromisoformat(value.strip())
    except ValueError:
        d = None
    if d is None or not value.strip()[:4].isdigit():
        raise InputError(f"scan '{text}': '{value}' is not a date",
                         "give the date as YYYY-MM-DD or YYYY-MM-DDTHH:MM, e.g. "
                         "visit1.limbscan@2026-01-05")
    return d.replace(tzinfo=None)


def parse_spec(text: str) -> ScanSpec:
    """``PATH@DATE[,doff=MIN][,ply=N][,label=TEXT]`` (the last ``@`` starts the date)."""
    if "@" not in text:
        raise InputError(f"scan '{text}' has no date", SPEC_HINT + ", e.g. visit1.limbscan@2026-01-05")
    path_text, _, rest = text.rpartition("@")
    if not path_text:
        raise InputError(f"scan '{text}' has no path", SPEC_HINT)
    date_text, *items = rest.split(",")
    extra: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if not eq or key not in ("doff", "ply", "label") or key in extra:
            raise InputError(f"scan '{text}': '{item}' is not one of doff=MIN, ply=N, label=TEXT "
                             "(each at most once)", SPEC_HINT)
        extra[key] = value.strip()
    return ScanSpec(
        path=Path(path_text).expanduser(),
        date=parse_date(date_text, text),
        minutes_since_doffing=_number("doff", extra["doff"], text, 0, 10_000) if "doff" in extra else None,
        sock_ply=_number("ply", extra["ply"], text, 0, 100) if "ply" in extra else None,
        label=extra.get("label", ""),
        text=text,
    )


def _result_folder(path: Path) -> ScanFolder | None:
    """The work folder holding a published result: ``path`` itself, or the default work
    folder of the scan folder ``path``."""
    for work in (path, default_work_dir(path)):
        folder = ScanFolder.of_work_dir(work)
        if any(folder.result_file(n).is_file() for n in RESULT_MESHES):
            return folder
    return None


def load_scan(spec: ScanSpec, role: str, scale: float = 1.0) -> Scan:
    """Read one scan's mesh (and, for a work folder, its published measurements' info);
    ``scale`` multiplies its coordinates (e.g. 1000 for metres)."""
    from limbscan.validation.meshes import load_mesh

    path = spec.path
    if not path.exists():
        raise InputError(f"{role} '{spec.text}': {path} does not exist",
                         "give a work folder (scan.limbscan/), a scan folder that has been run, "
                         "or an STL/PLY/OBJ mesh in mm")
    if path.is_dir():
        folder = _result_folder(path)
        if folder is None:
            raise InputError(f"{role} '{spec.text}': {path} holds no published limb mesh "
                             f"(result/{RESULT_MESHES[0]})",
                             "run 'limbscan run' on the scan first, or give a mesh file")
        source = next(folder.result_file(n) for n in RESULT_MESHES if folder.result_file(n).is_file())
        data = folder.load_measurements() or {}
        info = {k: data[k] for k in ("subject", "limb", "roi_spec") if data.get(k) not in (None, "")}
        mesh = load_mesh(source, role, scale)
        name = folder.work_dir.name.removesuffix(".limbscan") or folder.work_dir.name
        return Scan(spec, spec.label or name, mesh, source, folder.work_dir, info)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{role} '{spec.text}': {path} is neither a folder nor a mesh file",
                         f"give a work folder or a mesh ({', '.join(s[1:] for s in MESH_SUFFIXES)})")
    return Scan(spec, spec.label or path.stem, load_mesh(path, role, scale), path)


def load_series(texts: list[str], scale: float = 1.0) -> list[Scan]:
    """Parse and load every scan, sorted by date (ties keep the given order); labels are
    made unique. Meshes in other units than the first one's are refused."""
    from limbscan.validation.meshes import check_units

    if len(texts) < 2:
        raise InputError(f"a series needs at least 2 scans, got {len(texts)}",
                         "give two or more scans of the same limb, e.g. "
                         "limbscan track a.limbscan@2026-01-05 b.limbscan@2026-02-02 --out trend")
    specs = [parse_spec(t) for t in texts]
    scans = [load_scan(s, f"scan {i}", scale) for i, s in enumerate(specs, 1)]
    for i, s in enumerate(scans[1:], 2):
        check_units(s.mesh, scans[0].mesh, f"scan {i} ({s.spec.path})",
                    f"scan 1 ({scans[0].spec.path})", None)
    scans.sort(key=lambda s: s.spec.date)
    seen: dict[str, int] = {}
    for s in scans:
        n = seen.get(s.label, 0)
        seen[s.label] = n + 1
        if n:
            s.label = f"{s.label}-{n + 1}"
    return scans
