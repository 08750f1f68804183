"""The clinical figures of a limb mesh's ROI: volume, surface area, length and axial
slices (see :mod:`limbscan.measure`)."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.measure.frame import Axis, _to_frame, limb_frame
from limbscan.measure.levels import LevelFigures
from limbscan.measure.roi import RoiCut, cut_roi_axial
from limbscan.measure.sections import _plane_offset, _section, _section_figures


# ---------------------------------------------------------------------------- results
@dataclass(frozen=True)
class SliceMeasurement:
    """One axial slice (all in the axial frame, mm)."""

    height_mm: float
    """Height of the slice plane: z in the axial frame (see :mod:`limbscan.measure`)."""
    perimeter_mm: float
    """Length of the section contour (all its loops)."""
    area_mm2: float
    """Area enclosed by the section (outer loops minus holes)."""
    width_ml_mm: float
    """Medio-lateral width: extent of the section along the axial frame's x axis."""
    width_ap_mm: float
    """Antero-posterior width: extent of the section along the axial frame's y axis."""

    def to_json(self) -> dict[str, float]:
        return {"height_mm": self.height_mm, "perimeter_mm": self.perimeter_mm,
                "area_mm2": self.area_mm2, "width_ml_mm": self.width_ml_mm,
                "width_ap_mm": self.width_ap_mm}


@dataclass(frozen=True)
class Measurements:
    """The clinical figures of one mesh's ROI."""

    volume_ml: float
    """ROI volume in millilitres (cm^3)."""
    surface_area_cm2: float
    """Area of the limb surface inside the ROI (the cap excluded), cm^2."""
    roi_length_mm: float
    """Length of the ROI along the axis, distal end to cut plane."""
    slices: list[SliceMeasurement]
    """Slices at the centres of equal intervals of the ROI, proximal to distal."""
    cut_height_mm: float = 0.0
    """Height of the cut plane in the axial frame."""
    distal_height_mm: float = 0.0
    """Height of the distal end in the axial frame."""
    cap_area_cm2: float = 0.0
    """Area of the planar cap that closes the ROI at the cut (0 for a whole closed mesh)."""
    axis: str = "base-normal"
    """The axis choice the axial frame came from."""
    frame: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())
    """4x4 transform from mesh coordinates into the axial frame."""
    levels: LevelFigures | None = None
    """Named levels, residual limb length and shape class (:mod:`limbscan.measure.levels`)."""

    def to_json(self) -> dict[str, Any]:
        extra = self.levels.to_json() if self.levels is not None else {}
        return {**self._base_json(), **extra}

    def _base_json(self) -> dict[str, Any]:
        return {
            "volume_ml": self.volume_ml,
            "surface_area_cm2": self.surface_area_cm2,
            "roi_length_mm": self.roi_length_mm,
            "slices": [s.to_json() for s in self.slices],
            "cut_height_mm": self.cut_height_mm,
            "distal_height_mm": self.distal_height_mm,
            "cap_area_cm2": self.cap_area_cm2,
            "axis": self.axis,
            "frame": self.frame,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Measurements:
        slices = [SliceMeasurement(**{k: float(s[k]) for k in (
            "height_mm", "perimeter_mm", "area_mm2", "width_ml_mm", "width_ap_mm")})
            for s in data["slices"]]
        return cls(volume_ml=float(data["volume_ml"]),
                   surface_area_cm2=float(data["surface_area_cm2"]),
                   roi_length_mm=float(data["roi_length_mm"]), slices=slices,
                   cut_height_mm=float(data.get("cut_height_mm", 0.0)),
                   distal_height_mm=float(data.get("distal_height_mm", 0.0)),
                   cap_area_cm2=float(data.get("cap_area_cm2", 0.0)),
                   axis=str(data.get("axis", "base-normal")),
                   frame=data.get("frame", np.eye(4).tolist()),
                   levels=LevelFigures.from_json(data) if "levels" in data else None)

    def to_csv(self) -> str:
        """One row per slice, with the ROI figures repeated on each row; with ``levels``,
        then one row per named level (``slice`` empty, ``level`` its name) and four more
        columns: the level, its distance from the distal end, the residual limb length
        and the shape class (repeated)."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        lv = self.levels
        writer.writerow(["slice", "height_mm", "perimeter_mm", "area_mm2", "width_ml_mm",
                         "width_ap_mm", "volume_ml", "surface_area_cm2", "roi_length_mm"]
                        + (["level", "from_distal_mm", "residual_limb_length_mm", "shape_class"]
                           if lv is not None else []))
        roi = [f"{self.volume_ml:.4f}", f"{self.surface_area_cm2:.4f}", f"{self.roi_length_mm:.3f}"]
        clin = [f"{lv.residual_limb_length_mm:.3f}", lv.shape_class] if lv is not None else []
        for i, s in enumerate(self.slices, 1):
            writer.writerow([i, f"{s.height_mm:.3f}", f"{s.perimeter_mm:.3f}",
                             f"{s.area_mm2:.2f}", f"{s.width_ml_mm:.3f}", f"{s.width_ap_mm:.3f}",
                             *roi] + (["", f"{self.distal_height_mm - s.height_mm:.3f}", *clin]
                                      if lv is not None else []))
        for level in lv.levels if lv is not None else []:
            writer.writerow(["", f"{level.height_mm:.3f}", f"{level.perimeter_mm:.3f}",
                             f"{level.area_mm2:.2f}", f"{level.width_ml_mm:.3f}",
                             f"{level.width_ap_mm:.3f}", *roi, level.name,
                             f"{level.from_distal_mm:.3f}", *clin])
        return buf.getvalue()


def slice_heights(cut_height_mm: float, distal_height_mm: float, n_slices: int
                  ) -> list[float]:
    """Centres of ``n_slices`` equal intervals between the cut and the distal end."""
    if n_slices < 1:
        raise InputError(f"the number of slices must be at least 1, got {n_slices}")
    step = (distal_height_mm - cut_height_mm) / n_slices
    return [cut_height_mm + (i + 0.5) * step for i in range(n_slices)]


def _slices_axial(mesh_ax: trimesh.Trimesh, heights: Sequence[float]) -> list[SliceMeasurement]:
    out = []
    scale = float(np.ptp(mesh_ax.vertices, axis=0).max())
    for h in heights:
        hh = _plane_offset(mesh_ax.vertices[:, 2], float(h), scale)
        section = _section(mesh_ax, hh)
        if section.open_chains:
            raise InputError(f"the section at height {h:.2f} mm is not closed (the mesh "
                             f"has a hole there)", "close the mesh's holes first")
        if not section.loops:
            raise InputError(f"the mesh has no section at height {h:.2f} mm",
                             "give heights between the cut and the distal end")
        per, area, ml, ap = _section_figures(section)
        out.append(SliceMeasurement(float(h), per, area, ml, ap))
    return out


def slice_perimeters(mesh: trimesh.Trimesh, heights_mm: Sequence[float],
                     axis: Axis = "base-normal", frame: np.ndarray | None = None
                     ) -> list[SliceMeasurement]:
    """Sections of ``mesh`` at the given heights of the axial frame (``frame`` if given,
    else ``limb_frame(mesh, axis)``)."""
    T = limb_frame(mesh, axis) if frame is None else np.asarray(frame, dtype=np.float64)
    return _slices_axial(_to_frame(mesh, T), heights_mm)


def measure_mesh(mesh: trimesh.Trimesh, roi: RoiSpec, n_slices: int = 10,
                 axis: Axis = "base-normal", frame: np.ndarray | None = None
                 ) -> Measurements:
    """ROI volume, surface area, length and ``n_slices`` axial slices of ``mesh``."""
    cut = cut_roi_axial(mesh, roi, axis, frame)
    return measure_cut(cut, n_slices, axis)


def measure_cut(cut: RoiCut, n_slices: int = 10, axis: str = "base-normal") -> Measurements:
    """The figures of an already cut ROI."""
    m = cut.mesh
    heights = slice_heights(cut.cut_height_mm, cut.distal_height_mm, n_slices)
    slices = _slices_axial(m, heights)
    cap_area = float(m.area_faces[len(m.faces) - cut.n_cap_faces:].sum()) \
        if cut.n_cap_faces else 0.0
    volume = float(m.volume)
    if not math.isfinite(volume) or volume <= 0:
        raise InputError(f"the ROI has no positive volume ({volume:.3g} mm^3)",
                         "check the mesh's face orientation and units (mm)")
    return Measurements(
        volume_ml=volume / 1000.0,
        surface_area_cm2=(float(m.area) - cap_area) / 100.0,
        roi_length_mm=cut.distal_height_mm - cut.cut_height_mm,
        slices=slices,
        cut_height_mm=cut.cut_height_mm,
        distal_height_mm=cut.distal_height_mm,
        cap_area_cm2=cap_area / 100.0,
        axis=axis,
        frame=np.asarray(cut.frame).tolist(),
    )
