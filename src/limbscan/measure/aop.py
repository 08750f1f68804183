"""The limb as an AOP file (the AAOP's O&P CAD/CAM exchange format), and a reader.

Layout (plain text, one value a line, as AmpScan reads and writes it)::

    AAOP1                      format id (AmpScan writes it twice; the 2nd reads as a comment)
    AAOP1
    <comment lines>
    END COMMENTS
    CYLINDRICAL                coordinate system (the only one defined)
    LEFT | RIGHT | NONE        side
    <number of landmarks>      then for each: its name, its point count, then r, theta
                               (degrees), z of each point, one a line
    <number of spokes>
    <spoke spacing, degrees>   0: the spokes' angles follow, one a line
    <number of slices>
    <slice spacing, mm>        0: the slices' heights follow, one a line
    <radius>                   slice by slice (distal first), every spoke of a slice

Conventions of this module (and of AmpScan's reader and writer):

- z = 0 at the distal end, z grows proximally along the limb axis; a regular slice
  spacing ``d`` puts slice ``i`` at ``z = i * d``.
- theta is measured from +x toward +y; a regular spoke spacing ``d`` lists the spokes
  in AmpScan's order, spoke ``j`` at ``270 - (j + 1) * d`` degrees (from 270 - d down
  to -90, i.e. clockwise seen from proximal).
- The AOP frame is the axial frame (:mod:`limbscan.measure`) turned 180 degrees about
  its x axis and moved: ``x = x_ax - cx``, ``y = -(y_ax - cy)``, ``z = distal - z_ax``,
  with ``(cx, cy)`` the axis's place (the slices' area centroid). A rotation, not a
  mirror: a right limb stays a right limb.
- One radius per angle: each radius is the *outermost* crossing of the spoke with the
  exact section polygon, so undercuts (a surface folding back toward the axis) are
  flattened to the outer surface. A slice that misses the mesh (beyond the tip) has
  radius 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.fileio import write_text
from limbscan.measure.levels import section_centroid
from limbscan.measure.roi import distal_height
from limbscan.measure.sections import _plane_offset, _section

AOP_ID = "AAOP1"
SIDES = ("LEFT", "RIGHT", "NONE")
Side = Literal["LEFT", "RIGHT", "NONE"]
OFF_AXIS_AREA = 0.1
"""A slice whose area is above this fraction of the largest and that does not hold the
axis cannot be written as radii from the axis: an error."""


@dataclass
class AopShape:
    """An AOP shape: radii on slices x spokes in the AOP frame (module docstring)."""

    radii: np.ndarray
    """(n_slices, n_spokes) radii, mm."""
    heights_mm: np.ndarray
    """(n_slices,) z of each slice above the distal end, mm, increasing."""
    angles_deg: np.ndarray
    """(n_spokes,) angle of each spoke, degrees."""
    side: str = "NONE"
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    """Name -> (n, 3) points as (r mm, theta deg, z mm)."""
    comments: list[str] = field(default_factory=list)
    slice_spacing_mm: float = 0.0
    """The regular slice spacing (0: explicit heights)."""
    spoke_spacing_deg: float = 0.0
    """The regular spoke spacing (0: explicit angles)."""
    off_axis_slices: int = 0
    """Slices (small, near the tip) whose section does not hold the axis (writer only)."""

    def slice_areas(self) -> np.ndarray:
        """Area of each slice's polygon through its spoke points (mm^2)."""
        order = np.argsort(self.angles_deg)
        th = np.radians(self.angles_deg[order])
        r = self.radii[:, order]
        dth = np.diff(np.concatenate([th, th[:1] + 2 * np.pi]))
        return np.asarray(0.5 * (r * np.roll(r, -1, axis=1) * np.sin(dth)).sum(axis=1))

    def volume_mm3(self) -> float:
        """Volume between the first and last slice implied by the slices: their polygon
        areas, integrated over z by the trapezoid rule."""
        return float(np.trapezoid(self.slice_areas(), self.heights_mm))

    def points(self) -> np.ndarray:
        """(n_slices, n_spokes, 3) Cartesian points in the AOP frame."""
        th = np.radians(self.angles_deg)[None, :]
        z = np.broadcast_to(self.heights_mm[:, None], self.radii.shape)
        return np.stack([self.radii * np.cos(th), self.radii * np.sin(th), z], axis=-1)


def regular_spokes(n_spokes: int) -> tuple[np.ndarray, float]:
    """The angles (deg) of ``n_spokes`` evenly spaced spokes in AmpScan's order, and the
    spacing."""
    d = 360.0 / n_spokes
    return 270.0 - d * (np.arange(n_spokes) + 1.0), d


# ---------------------------------------------------------------------------- sampling
def _loops_2d(loops: list[np.ndarray], cx: float, cy: float) -> list[np.ndarray]:
    return [np.stack([lp[:, 0] - cx, -(lp[:, 1] - cy)], axis=1) for lp in loops]


def _ray_radii(loops: list[np.ndarray], angles_deg: np.ndarray) -> tuple[np.ndarray, bool]:
    """Outermost crossing of each spoke from the origin with the loops' segments, and
    whether the origin lies inside the section (its winding number over the loops)."""
    p = np.concatenate(loops)
    q = np.concatenate([np.roll(lp, -1, axis=0) for lp in loops])
    e = q - p
    th = np.radians(angles_deg)
    ux, uy = np.cos(th)[:, None], np.sin(th)[:, None]
    det = e[None, :, 0] * uy - ux * e[None, :, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (e[None, :, 0] * p[None, :, 1] - p[None, :, 0] * e[None, :, 1]) / det
        s = (ux * p[None, :, 1] - uy * p[None, :, 0]) / det
    tol = 1e-9
    hit = (np.abs(det) > 1e-15) & (t >= 0) & (s >= -tol) & (s <= 1 + tol)
    radii = np.where(hit, t, 0.0).max(axis=1)
    turn = np.arctan2(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0], (p * q).sum(axis=1))
    inside = abs(float(turn.sum())) > np.pi
    return radii, inside


def _section_loops(mesh_ax: trimesh.Trimesh, height: float, scale: float) -> list[np.ndarray]:
    section = _section(mesh_ax, _plane_offset(mesh_ax.vertices[:, 2], height, scale))
    if section.open_chains:
        raise InputError(f"the section at height {height:.1f} mm of the axial frame is not "
                         "closed (the mesh has a hole there)",
                         "close the mesh's holes first (stage smooth) or shorten the ROI")
    return section.loops


def _centroid(loops: list[np.ndarray]) -> tuple[float, float, float]:
    """Area and centroid (x, y) of a section (holes subtract)."""
    area, cx, cy, _ = section_centroid(loops)
    return area, cx, cy


def sample_aop(mesh_ax: trimesh.Trimesh, n_slices: int | None = None, n_spokes: int = 72,
               side: str = "NONE", landmarks: Mapping[str, Sequence[Sequence[float]]] | None
               = None, comments: Sequence[str] = (), slice_mm: float = 5.0,
               length_mm: float | None = None, distal_height_mm: float | None = None,
               centre_xy: tuple[float, float] | None = None) -> AopShape:
    """Sample ``mesh_ax`` (axial frame, closed over the sampled heights) as an AOP shape.

    Slices run from the distal end (z = 0) to ``length_mm`` (default: to the mesh's
    lowest point), ``slice_mm`` apart (then ``floor(length / slice_mm) + 1`` slices) or
    ``n_slices`` evenly spread. ``landmarks`` are points in the axial frame."""
    if n_spokes < 3 or n_spokes > 36000:
        raise InputError(f"an AOP needs 3 to 36000 spokes, got {n_spokes}")
    side = side.upper()
    if side not in SIDES:
        raise InputError(f"the AOP side must be one of {', '.join(SIDES)}, got {side!r}")
    distal = distal_height(mesh_ax) if distal_height_mm is None else float(distal_height_mm)
    zmin = float(mesh_ax.vertices[:, 2].min())
    length = distal - zmin if length_mm is None else float(length_mm)
    if not 0 < length <= distal - zmin + 1e-6:
        raise InputError(f"the AOP length {length:.1f} mm does not fit the mesh "
                         f"({distal - zmin:.1f} mm from its distal end to its lowest point)")
    if n_slices is None:
        if slice_mm <= 0:
            raise InputError(f"the AOP slice spacing must be positive, got {slice_mm}")
        spacing = float(slice_mm)
        n = math.floor(length / spacing + 1e-9) + 1
    else:
        if n_slices < 2:
            raise InputError(f"an AOP needs at least 2 slices, got {n_slices}")
        n, spacing = int(n_slices), length / (n_slices - 1)
    if n < 2:
        raise InputError(f"the AOP slice spacing {spacing:g} mm is longer than the limb "
                         f"({length:.1f} mm)", "give a smaller measure.aop_slice_mm")
    z_aop = np.arange(n) * spacing
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    sections = [_section_loops(mesh_ax, distal - float(z), scale) for z in z_aop]
    figures = [_centroid(lp) if lp else (0.0, 0.0, 0.0) for lp in sections]
    areas = np.array([f[0] for f in figures])
    if centre_xy is None:
        if areas.sum() <= 0:
            raise InputError("the mesh has no section between its distal end and the cut")
        cx = float(np.dot(areas, [f[1] for f in figures]) / areas.sum())
        cy = float(np.dot(areas, [f[2] for f in figures]) / areas.sum())
    else:
        cx, cy = map(float, centre_xy)
    angles, d_spoke = regular_spokes(n_spokes)
    radii = np.zeros((n, n_spokes))
    off_axis = 0
    for i, loops in enumerate(sections):
        if not loops:
            continue
        radii[i], inside = _ray_radii(_loops_2d(loops, cx, cy), angles)
        if not inside:
            if areas[i] > OFF_AXIS_AREA * areas.max():
                raise InputError(
                    f"the limb's axis leaves its section {z_aop[i]:.1f} mm from the distal "
                    "end: the shape cannot be written as one radius per angle",
                    "check the limb axis (measure.axis) and the ROI")
            off_axis += 1
    marks = {name: _to_cylindrical(np.asarray(pts, dtype=np.float64).reshape(-1, 3),
                                   cx, cy, distal)
             for name, pts in (landmarks or {}).items()}
    header = [*comments,
              f"axis at x = {cx:.3f}, y = {cy:.3f} mm of the axial frame, distal end at "
              f"its z = {distal:.3f} mm"]
    return AopShape(radii, z_aop, angles, side, marks, header, spacing, d_spoke, off_axis)


def _to_cylindrical(points_ax: np.ndarray, cx: float, cy: float, distal: float) -> np.ndarray:
    x = points_ax[:, 0] - cx
    y = -(points_ax[:, 1] - cy)
    z = distal - points_ax[:, 2]
    return np.stack([np.hypot(x, y), np.degrees(np.arctan2(y, x)), z], axis=1)


# ---------------------------------------------------------------------------- writing
def _check_line(text: str, what: str) -> str:
    line = " ".join(str(text).split())
    if line.upper() == "END COMMENTS":
        raise InputError(f"an AOP {what} cannot read 'END COMMENTS'")
    return line


def format_aop(shape: AopShape) -> str:
    """The AOP text of ``shape`` (regular spacings where the shape has them)."""
    out = [AOP_ID, AOP_ID]
    out += [_check_line(c, "comment") for c in shape.comments]
    out += ["END COMMENTS", "CYLINDRICAL", shape.side, str(len(shape.landmarks))]
    for name, pts in shape.landmarks.items():
        label = _check_line(name, "landmark name")
        if not label or label.lstrip("-").replace(".", "", 1).isdigit():
            raise InputError(f"an AOP landmark needs a name that is not a number, got {name!r}")
        out += [label, str(len(pts))]
        for r, t, z in np.asarray(pts, dtype=np.float64).reshape(-1, 3):
            out += [f"{r:f}", f"{t:f}", f"{z:f}"]
    n_sp = len(shape.angles_deg)
    if shape.spoke_spacing_deg > 0:
        out += [str(n_sp), f"{shape.spoke_spacing_deg:f}"]
    else:
        out += [str(n_sp), "0", *(f"{a:f}" for a in shape.angles_deg)]
    n_sl = len(shape.heights_mm)
    if shape.slice_spacing_mm > 0:
        out += [str(n_sl), f"{shape.slice_spacing_mm:f}"]
    else:
        out += [str(n_sl), "0", *(f"{h:f}" for h in shape.heights_mm)]
    out += [f"{r:f}" for r in np.asarray(shape.radii, dtype=np.float64).ravel()]
    return "\n".join(out) + "\n"


def write_aop(mesh_ax: trimesh.Trimesh, path: str | Path | None = None,
              n_slices: int | None = None, n_spokes: int = 72, side: str = "NONE",
              landmarks: Mapping[str, Sequence[Sequence[float]]] | None = None,
              comments: Sequence[str] = (), *, slice_mm: float = 5.0,
              length_mm: float | None = None, distal_height_mm: float | None = None
              ) -> tuple[AopShape, str]:
    """Sample ``mesh_ax`` (:func:`sample_aop`) and write it to ``path`` (atomically;
    None: only return it). Returns the shape and its text."""
    shape = sample_aop(mesh_ax, n_slices, n_spokes, side, landmarks, comments,
                       slice_mm=slice_mm, length_mm=length_mm,
                       distal_height_mm=distal_height_mm)
    text = format_aop(shape)
    if path is not None:
        write_text(Path(path), text)
    return shape, text


# ---------------------------------------------------------------------------- reading
class _Lines:
    def __init__(self, text: str, source: str) -> None:
        self.lines = text.splitlines()
        self.i = 0
        self.source = source

    def fail(self, what: str, got: str | None = None) -> InputError:
        where = f"{self.source} line {self.i + 1}"
        if got is None:
            return InputError(f"{where}: the file ends where {what} should be",
                              "the AOP file is cut short: export it again")
        return InputError(f"{where}: expected {what}, got {got[:40]!r}",
                          "check the file against the AOP layout (docs/outputs.md)")

    def next(self, what: str) -> str:
        if self.i >= len(self.lines):
            raise self.fail(what)
        line = self.lines[self.i].strip()
        self.i += 1
        return line

    def number(self, what: str, lo: float = -math.inf, hi: float = math.inf) -> float:
        line = self.next(what)
        token = line.split()[0] if line.split() else ""
        try:
            v = float(token)
        except ValueError:
            self.i -= 1
            raise self.fail(what, line) from None
        if not (math.isfinite(v) and lo <= v <= hi):
            self.i -= 1
            raise self.fail(f"{what} between {lo:g} and {hi:g}", line)
        return v

    def count(self, what: str, lo: int, hi: int) -> int:
        v = self.number(what, lo, hi)
        if v != int(v):
            self.i -= 1
            raise self.fail(f"{what} (an integer)", self.lines[self.i])
        return int(v)


MAX_COUNT = 100_000


def read_aop(text: str, source: str = "the AOP file") -> AopShape:
    """Parse an AOP file's text (module docstring). Anything that does not follow the
    layout is an :class:`InputError` naming the line."""
    lines = _Lines(text, source)
    first = lines.next(f"the header '{AOP_ID}'") if lines.lines else ""
    if first != AOP_ID:
        lines.i = 0
        raise lines.fail(f"the header '{AOP_ID}' (an AOP file)", first)
    comments: list[str] = []
    while True:
        line = lines.next("'END COMMENTS'")
        if line.upper() == "END COMMENTS":
            break
        comments.append(line)
    while comments and comments[0] == AOP_ID:
        comments.pop(0)
    cys = lines.next("the coordinate system")
    if cys.upper() != "CYLINDRICAL":
        lines.i -= 1
        raise lines.fail("'CYLINDRICAL' (the only coordinate system read)", cys)
    side = lines.next("the side").upper()
    if side not in SIDES:
        lines.i -= 1
        raise lines.fail("the side (LEFT, RIGHT or NONE)", side)
    marks: dict[str, np.ndarray] = {}
    for _ in range(lines.count("the number of landmarks", 0, MAX_COUNT)):
        name = lines.next("a landmark name")
        n_pts = lines.count(f"the point count of landmark {name!r}", 0, MAX_COUNT)
        pts = [[lines.number("a landmark's r (mm)", 0),
                lines.number("a landmark's theta (degrees)", -720, 720),
                lines.number("a landmark's z (mm)")] for _ in range(n_pts)]
        marks[name] = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    n_spokes = lines.count("the number of spokes", 3, MAX_COUNT)
    d_spoke = lines.number("the spoke spacing (degrees)", 0, 360.0 / n_spokes + 1e-6)
    if d_spoke > 0:
        angles = 270.0 - d_spoke * (np.arange(n_spokes) + 1.0)
    else:
        angles = np.array([lines.number("a spoke angle (degrees)", -720, 720)
                           for _ in range(n_spokes)])
        if len(np.unique(np.mod(angles, 360.0))) != n_spokes:
            raise InputError(f"{source}: two spokes share an angle",
                             "give each spoke its own angle")
    n_slices = lines.count("the number of slices", 1, MAX_COUNT)
    if n_slices * n_spokes > 10_000_000:
        raise InputError(f"{source}: {n_slices} slices x {n_spokes} spokes is not a limb")
    d_slice = lines.number("the slice spacing (mm)", 0, 10_000)
    if d_slice > 0:
        heights = np.arange(n_slices) * d_slice
    else:
        heights = np.array([lines.number("a slice height (mm)") for _ in range(n_slices)])
        if np.any(np.diff(heights) <= 0):
            raise InputError(f"{source}: the slice heights do not increase",
                             "list the slices from the distal end (z = 0) upward")
    radii = np.array([lines.number("a radius (mm)", 0, 100_000)
                      for _ in range(n_slices * n_spokes)]).reshape(n_slices, n_spokes)
    rest = [ln for ln in lines.lines[lines.i:] if ln.strip()]
    if rest:
        raise lines.fail("the end of the file after the last radius", rest[0])
    return AopShape(radii, heights, angles, side, marks, comments, d_slice, d_spoke)

