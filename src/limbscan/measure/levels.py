"""Measurements at named clinical levels, the residual limb length and the shape class
(see :mod:`limbscan.measure`).

Heights
    ``height_mm`` is a z coordinate in the axial frame, like every height of
    :mod:`limbscan.measure` (z runs from the proximal end toward the distal end, which
    lies at ``distal_height_mm``). ``from_distal_mm`` is the distance of the level from
    the distal end along the axis (``distal_height_mm - height_mm``): the z of the AOP
    export (:mod:`limbscan.measure.aop`), whose z = 0 is the distal end.

Widths
    The axial frame's x and y are not anatomical: with ``axis: base-normal`` they are the
    marker board's axes (x from the board's centre toward the tag with the lowest id,
    :func:`limbscan.markers.map.marker_frame`), with ``axis: principal`` the surface's
    second and third principal axes. So the medio-lateral and antero-posterior widths here are caliper
    widths along the *section's own principal axes* (of its area): ``width_ml_mm`` along
    the major axis, ``width_ap_mm`` along the minor one, with ``ml_angle_deg`` the major
    axis's angle from the frame's x axis. A transtibial section near the knee is wider
    medio-laterally than antero-posteriorly, which is the assumption that names them; on
    a round section the two widths are both the diameter whatever the angle. (The axial
    slices of :mod:`limbscan.measure.figures` keep the frame's x/y extents.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.measure.roi import distal_height
from limbscan.measure.sections import _plane_offset, _section, _section_figures

ShapeClass = Literal["conical", "cylindrical", "bulbous"]

TAPER_CONICAL = 0.85
"""Distal-third / proximal perimeter ratio below which a limb is conical (see
:func:`shape_class`)."""
BULB_RATIO = 1.03
"""Distal-third / mid-limb perimeter ratio above which a limb is bulbous."""


@dataclass(frozen=True)
class LevelMeasurement:
    """The section of a limb at one named level (axial frame, mm)."""

    name: str
    height_mm: float
    """z of the level in the axial frame."""
    perimeter_mm: float
    """Length of the section contour (all its loops)."""
    area_mm2: float
    """Area enclosed by the section (outer loops minus holes)."""
    width_ml_mm: float
    """Medio-lateral width: extent along the section's major principal axis."""
    width_ap_mm: float
    """Antero-posterior width: extent along the section's minor principal axis."""
    from_distal_mm: float = 0.0
    """Distance from the distal end along the axis (the AOP's z)."""
    ml_angle_deg: float = 0.0
    """Angle of the ML (major) axis from the axial frame's x axis, in [0, 180)."""

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "height_mm": self.height_mm,
                "from_distal_mm": self.from_distal_mm, "perimeter_mm": self.perimeter_mm,
                "area_mm2": self.area_mm2, "width_ml_mm": self.width_ml_mm,
                "width_ap_mm": self.width_ap_mm, "ml_angle_deg": self.ml_angle_deg}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LevelMeasurement:
        return cls(name=str(data["name"]), height_mm=float(data["height_mm"]),
                   perimeter_mm=float(data["perimeter_mm"]), area_mm2=float(data["area_mm2"]),
                   width_ml_mm=float(data["width_ml_mm"]),
                   width_ap_mm=float(data["width_ap_mm"]),
                   from_distal_mm=float(data.get("from_distal_mm", 0.0)),
                   ml_angle_deg=float(data.get("ml_angle_deg", 0.0)))


def section_centroid(loops: list[np.ndarray]) -> tuple[float, float, float, float]:
    """Area, centroid (x, y) and signed area of a section's loops (Green's theorem; loops
    of opposite orientation, holes, subtract); (0, 0, 0, 0) for a degenerate section."""
    a = cx = cy = 0.0
    for lp in loops:
        x, y = lp[:, 0], lp[:, 1]
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        c = x * y1 - x1 * y
        a += 0.5 * float(c.sum())
        cx += float(((x + x1) * c).sum()) / 6.0
        cy += float(((y + y1) * c).sum()) / 6.0
    if abs(a) < 1e-12:
        return 0.0, 0.0, 0.0, 0.0
    return abs(a), cx / a, cy / a, a


def _principal_widths(loops: list[np.ndarray]) -> tuple[float, float, float]:
    """Extents along the major and minor principal axes of the section's area and the
    major axis's angle (deg, [0, 180)). Second moments by Green's theorem over the
    loops with their signed areas, so holes count negatively."""
    area, cx, cy, a_tot = section_centroid(loops)
    if area == 0.0:
        pts = np.concatenate(loops)[:, :2]
        return float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 0.0
    ixx = iyy = ixy = 0.0
    for lp in loops:
        x, y = lp[:, 0] - cx, lp[:, 1] - cy
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        c = x * y1 - x1 * y
        ixx += float(((x * x + x * x1 + x1 * x1) * c).sum()) / 12.0   # integral of x^2
        iyy += float(((y * y + y * y1 + y1 * y1) * c).sum()) / 12.0   # integral of y^2
        ixy += float(((x * y1 + 2 * x * y + 2 * x1 * y1 + x1 * y) * c).sum()) / 24.0
    cov = np.array([[ixx, ixy], [ixy, iyy]]) / a_tot
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, int(np.argmax(evals))]
    minor = np.array([-major[1], major[0]])
    pts = np.concatenate(loops)[:, :2]
    ml = float(np.ptp(pts @ major))
    ap = float(np.ptp(pts @ minor))
    angle = math.degrees(math.atan2(float(major[1]), float(major[0]))) % 180.0
    return ml, ap, angle


def _level(mesh_ax: trimesh.Trimesh, name: str, height: float, distal: float,
           scale: float) -> LevelMeasurement:
    hh = _plane_offset(mesh_ax.vertices[:, 2], float(height), scale)
    section = _section(mesh_ax, hh)
    if section.open_chains:
        raise InputError(f"the section at level '{name}' (height {height:.1f} mm) is not "
                         "closed (the mesh has a hole there)",
                         "close the mesh's holes first or move the level")
    if not section.loops:
        raise InputError(f"level '{name}' at height {height:.1f} mm "
                         f"({distal - height:.1f} mm from the distal end) misses the mesh",
                         "give levels between the ROI cut and the distal end")
    per, area, _, _ = _section_figures(section)
    ml, ap, angle = _principal_widths(section.loops)
    return LevelMeasurement(name, float(height), per, area, ml, ap,
                            from_distal_mm=float(distal - height), ml_angle_deg=angle)


def measure_levels(mesh_ax: trimesh.Trimesh, levels: Sequence[tuple[str, float]],
                   distal_height_mm: float | None = None) -> list[LevelMeasurement]:
    """Perimeter, area and ML/AP widths of ``mesh_ax`` (axial frame, closed at the
    levels) at each ``(name, height_mm)``, ``height_mm`` a z of the axial frame (use
    :func:`level_height` for a distance from the distal end). ``distal_height_mm``
    (default: :func:`~limbscan.measure.roi.distal_height`) gives ``from_distal_mm``.

    Raises :class:`InputError` for a level that misses the mesh or cuts a hole."""
    distal = distal_height(mesh_ax) if distal_height_mm is None else float(distal_height_mm)
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    return [_level(mesh_ax, name, h, distal, scale) for name, h in levels]


def level_height(from_distal_mm: float, distal_height_mm: float) -> float:
    """z in the axial frame of a level ``from_distal_mm`` from the distal end."""
    return float(distal_height_mm) - float(from_distal_mm)


def point_height(point_mm: Sequence[float], frame: np.ndarray) -> float:
    """z in the axial frame of a point (mesh / marker-frame coordinates), i.e. the
    point projected on the axis."""
    p = np.asarray(frame, dtype=np.float64) @ np.array([*map(float, point_mm), 1.0])
    return float(p[2])


def residual_limb_length(distal_height_mm: float, reference_height_mm: float) -> float:
    """Residual limb length along the axis: the distal end to a proximal reference level
    (by ISO 8548-2 for a transtibial limb the medial joint line; the measure stage uses
    the level named ``MJL``, else ``MPT``, else the ROI's cut)."""
    length = float(distal_height_mm) - float(reference_height_mm)
    if length <= 0:
        raise InputError(f"the reference level (height {reference_height_mm:.1f} mm) is not "
                         f"proximal of the distal end (height {distal_height_mm:.1f} mm)",
                         "give a reference level between the cut and the distal end")
    return length


def perimeter_profile(mesh_ax: trimesh.Trimesh, distal_height_mm: float,
                      reference_height_mm: float, n: int = 30
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Perimeters at ``n`` levels evenly spread over the centres of ``n`` equal intervals
    from the reference to the distal end: (distance from the distal end, perimeter)."""
    length = residual_limb_length(distal_height_mm, reference_height_mm)
    s = (np.arange(n) + 0.5) * length / n
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    per = []
    for d in s:
        h = _plane_offset(mesh_ax.vertices[:, 2], distal_height_mm - float(d), scale)
        section = _section(mesh_ax, h)
        per.append(sum(float(np.linalg.norm(np.roll(lp, -1, 0) - lp, axis=1).sum())
                       for lp in section.loops))
    return s, np.asarray(per)


def shape_ratios(from_distal_mm: ArrayLike, perimeters_mm: ArrayLike) -> dict[str, float]:
    """The two ratios :func:`shape_class` decides on.

    Over the limb's length L (distal end to the largest distance given):
    ``P_dist`` = the largest perimeter in the distal third (its largest, so that the
    rounding of the end cap, which always shrinks the last centimetres, does not count
    as taper), ``P_mid`` = the perimeter at L/2, ``P_prox`` = the perimeter at 0.9 L
    (near the proximal reference, clear of the cut's rim); both interpolated.
    ``taper`` = P_dist / P_prox, ``bulb`` = P_dist / P_mid."""
    s = np.asarray(from_distal_mm, dtype=np.float64)
    p = np.asarray(perimeters_mm, dtype=np.float64)
    if s.ndim != 1 or len(s) < 3 or s.shape != p.shape:
        raise InputError("a perimeter profile needs at least 3 levels (distance, perimeter)")
    order = np.argsort(s)
    s, p = s[order], p[order]
    length = float(s[-1])
    distal = p[s <= length / 3.0]
    p_dist = float(distal.max()) if len(distal) else float(p[0])
    p_mid = float(np.interp(0.5 * length, s, p))
    p_prox = float(np.interp(0.9 * length, s, p))
    if p_mid <= 0 or p_prox <= 0:
        raise InputError("the perimeter profile has an empty section mid-limb",
                         "check the mesh and the ROI")
    return {"taper": p_dist / p_prox, "bulb": p_dist / p_mid,
            "p_distal_mm": p_dist, "p_mid_mm": p_mid, "p_proximal_mm": p_prox}


def shape_class(from_distal_mm: ArrayLike, perimeters_mm: ArrayLike) -> ShapeClass:
    """ISO 8548-2's residual limb shape from a perimeter profile (distances from the
    distal end and perimeters, see :func:`shape_ratios`).

    - **bulbous** when the distal third is wider than mid-limb: ``bulb`` > 1.03
      (:data:`BULB_RATIO`). 3 % of a 300 mm perimeter is 9 mm, above a tape's
      repeatability (about 5 mm) and far above this pipeline's (< 1 mm), so a straight
      limb's noise does not make it bulbous;
    - else **conical** when the distal third is at least 15 % narrower than the proximal
      level: ``taper`` < 0.85 (:data:`TAPER_CONICAL`), a radius loss of about 7.5 mm
      on a 50 mm radius, a taper visible by eye and larger than a day's volume change
      (about +-4 % of perimeter);
    - else **cylindrical**.

    ISO 8548-2 names the shapes but gives no numbers; the thresholds are this
    project's choice for those reasons."""
    r = shape_ratios(from_distal_mm, perimeters_mm)
    if r["bulb"] > BULB_RATIO:
        return "bulbous"
    if r["taper"] < TAPER_CONICAL:
        return "conical"
    return "cylindrical"



# ---------------------------------------------------------------------------- named levels
LENGTH_REFERENCES = ("MJL", "MPT")
"""Level names, in order of preference, that the residual limb length is measured from
(ISO 8548-2 measures a transtibial limb from the medial joint line; the mid-patellar
tendon is the usual socket reference just below it)."""
MIN_DISTAL_MM = 10.0
"""Default levels stop this far from the distal end (the end cap's sections shrink to a
point there: no perimeter a tape would take)."""


@dataclass(frozen=True)
class LevelFigures:
    """The figures at named levels, the residual limb length and the shape class."""

    levels: list[LevelMeasurement]
    reference: str
    """The proximal reference: ``landmark`` (``roi.landmark_mm``) or ``cut`` (the ROI's cut)."""
    reference_height_mm: float
    residual_limb_length_mm: float
    length_from: str
    """The level the residual limb length is measured from (``MJL``, ``MPT`` or the
    reference's name)."""
    shape_class: ShapeClass
    shape_ratios: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return {"levels": [lv.to_json() for lv in self.levels],
                "level_reference": self.reference,
                "level_reference_height_mm": self.reference_height_mm,
                "residual_limb_length_mm": self.residual_limb_length_mm,
                "residual_limb_length_from": self.length_from,
                "shape_class": self.shape_class, "shape_ratios": self.shape_ratios}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LevelFigures:
        """From :meth:`to_json`'s keys (e.g. in a measurements document)."""
        shape = str(data["shape_class"])
        if shape not in ("conical", "cylindrical", "bulbous"):
            raise InputError(f"unknown shape class {shape[:20]!r}")
        return cls([LevelMeasurement.from_json(d) for d in data["levels"]],
                   str(data["level_reference"]), float(data["level_reference_height_mm"]),
                   float(data["residual_limb_length_mm"]),
                   str(data["residual_limb_length_from"]), shape,  # type: ignore[arg-type]
                   {k: float(v) for k, v in data.get("shape_ratios", {}).items()})


def level_heights(roi: RoiSpec, frame: np.ndarray, distal_height_mm: float,
                  cut_height_mm: float, step_mm: float = 50.0
                  ) -> tuple[list[tuple[str, float]], str, float]:
    """The named levels' heights in the axial frame, the reference's name and height.

    ``roi.levels`` when given (a distance from the distal end, or a point projected on
    the axis); otherwise the default levels: the proximal reference (the ROI landmark if
    given, else the cut) and every ``step_mm`` distal of it down to
    :data:`MIN_DISTAL_MM` from the distal end, named ``<reference>-<mm>``
    (``cut``, ``cut-50``, ``cut-100``, ...): a transtibial measuring form's perimeters
    every 5 cm from the MPT, with the MPT at the ROI's top when the ROI is set by it."""
    if roi.landmark_mm is not None:
        ref, ref_h = "landmark", point_height(roi.landmark_mm, frame)
    else:
        ref, ref_h = "cut", float(cut_height_mm)
    given = roi.named_levels()
    if given:
        out = [(name, point_height(v, frame) if isinstance(v, tuple)
                else level_height(v, distal_height_mm)) for name, v in given]
        return out, ref, ref_h
    out = [(ref, ref_h)]
    k = 1
    while distal_height_mm - (ref_h + k * step_mm) >= MIN_DISTAL_MM:
        out.append((f"{ref}-{k * step_mm:g}", ref_h + k * step_mm))
        k += 1
    return out, ref, ref_h


def measure_named_levels(limb_ax: trimesh.Trimesh, roi: RoiSpec, frame: np.ndarray,
                         distal_height_mm: float, cut_height_mm: float,
                         step_mm: float = 50.0) -> LevelFigures:
    """:func:`level_heights`, measured on ``limb_ax`` (the limb in the axial frame), with
    the residual limb length (from the level named ``MJL``, else ``MPT``, else the
    reference) and the shape class of the perimeter profile from the reference to the
    distal end."""
    heights, ref, ref_h = level_heights(roi, frame, distal_height_mm, cut_height_mm, step_mm)
    levels = measure_levels(limb_ax, heights, distal_height_mm)
    by_name = {lv.name.upper(): lv for lv in levels}
    length_from, from_h = ref, ref_h
    for name in LENGTH_REFERENCES:
        if name in by_name:
            length_from, from_h = by_name[name].name, by_name[name].height_mm
            break
    length = residual_limb_length(distal_height_mm, from_h)
    s, p = perimeter_profile(limb_ax, distal_height_mm,
                             max(ref_h, float(limb_ax.vertices[:, 2].min())))
    ratios = shape_ratios(s, p)
    return LevelFigures(levels, ref, ref_h, length, length_from, shape_class(s, p), ratios)
