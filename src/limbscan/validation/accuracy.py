"""``limbscan compare`` logic: align a test mesh onto a reference and compute the
paper's accuracy metrics inside the reference's ROI.

The ROI is cut on the *reference* with :mod:`limbscan.measure` (same definition
as ``limbscan measure``); its cut plane and slice heights, in the reference's axial
frame, are then applied unchanged to the registered test mesh, so volumes and
perimeters of both are measured on identical planes."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.measure.figures import Measurements, measure_cut, slice_perimeters
from limbscan.measure.frame import Axis, limb_frame
from limbscan.measure.roi import cut_roi_axial
from limbscan.validation.meshes import check_units, load_mesh
from limbscan.validation.metrics import SurfaceComparison, surface_metrics
from limbscan.validation.registration import Registration, identity_registration, register
from limbscan.validation.thresholds import ACCURACY_THRESHOLDS, evaluate

log = logging.getLogger(__name__)

MIN_MATCHED = 0.95
"""Below this fraction of reference ROI vertices reaching the test surface, warn."""


@dataclass(frozen=True)
class CompareOptions:
    align: bool = True
    """Register the test mesh onto the reference (FPFH + RANSAC, multi-scale ICP)."""
    roi: RoiSpec = field(default_factory=RoiSpec)
    """ROI applied to the reference (as in ``limbscan measure``)."""
    axis: Axis = "base-normal"
    """Limb axis of the reference's axial frame (see :mod:`limbscan.measure`)."""
    n_slices: int = 10
    """Axial slices for the perimeter errors."""
    max_distance_mm: float = 10.0
    """Radial errors larger than this count as 'no test surface found'."""
    voxel_mm: float | None = None
    """Coarse registration voxel (default: 1/50 of the reference's diagonal)."""


@dataclass
class Comparison:
    test_name: str
    ref_name: str
    options: CompareOptions
    registration: Registration
    surface: SurfaceComparison
    ref_measurements: Measurements | None
    test_measurements: Measurements | None
    volume_error_pct: float | None
    perimeter_errors_pct: list[float]
    warnings: list[str]
    test_aligned: trimesh.Trimesh
    ref: trimesh.Trimesh
    frame: np.ndarray
    """Reference axial frame (4x4, mesh coordinates -> axial)."""
    cut_height_mm: float
    seconds: float = 0.0

    def figures(self) -> dict[str, Any]:
        """Every scalar figure, keyed as in the thresholds."""
        m = self.surface.metrics.to_json()
        per = self.perimeter_errors_pct
        m["volume_error_pct"] = self.volume_error_pct
        m["perimeter_error_pct"] = float(np.mean(per)) if per else None
        m["perimeter_error_max_abs_pct"] = float(np.max(np.abs(per))) if per else None
        m["volume_ref_ml"] = self.ref_measurements.volume_ml if self.ref_measurements else None
        m["volume_test_ml"] = self.test_measurements.volume_ml if self.test_measurements else None
        m["volume_difference_ml"] = (
            m["volume_test_ml"] - m["volume_ref_ml"]
            if m["volume_test_ml"] is not None and m["volume_ref_ml"] is not None
            else None
        )
        if self.ref_measurements and self.test_measurements:
            diffs = [
                t.perimeter_mm - r.perimeter_mm
                for t, r in zip(self.test_measurements.slices, self.ref_measurements.slices, strict=True)
            ]
            m["perimeter_difference_mm"] = float(np.mean(diffs))
        else:
            m["perimeter_difference_mm"] = None
        m["icp_fitness"] = self.registration.fitness
        m["icp_inlier_rmse_mm"] = self.registration.inlier_rmse_mm
        return m

    def checks(self) -> list[dict[str, Any]]:
        return evaluate(self.figures(), ACCURACY_THRESHOLDS)

    @property
    def passed(self) -> bool:
        """All measured thresholds pass and the alignment converged."""
        return self.registration.converged and all(c["passed"] is not False for c in self.checks())

    def to_json(self) -> dict[str, Any]:
        slices = []
        if self.ref_measurements:
            tm = (
                self.test_measurements.slices
                if self.test_measurements
                else [None] * len(self.ref_measurements.slices)
            )
            for i, r in enumerate(self.ref_measurements.slices):
                t = tm[i]
                slices.append(
                    {
                        "height_mm": r.height_mm,
                        "perimeter_ref_mm": r.perimeter_mm,
                        "perimeter_test_mm": t.perimeter_mm if t else None,
                        "perimeter_error_pct": self.perimeter_errors_pct[i]
                        if i < len(self.perimeter_errors_pct)
                        else None,
                    }
                )
        o = self.options
        return {
            "test": self.test_name,
            "reference": self.ref_name,
            "passed": self.passed,
            "figures": self.figures(),
            "checks": self.checks(),
            "slices": slices,
            "registration": self.registration.to_json(),
            "roi": {
                "length_mm": o.roi.length_mm,
                "height_mm": o.roi.height_mm,
                "landmark_mm": list(o.roi.landmark_mm) if o.roi.landmark_mm else None,
                "axis": o.axis,
                "cut_height_mm": self.cut_height_mm,
                "frame": np.asarray(self.frame).tolist(),
            },
            "reference_measurements": self.ref_measurements.to_json() if self.ref_measurements else None,
            "test_measurements": self.test_measurements.to_json() if self.test_measurements else None,
            "options": {
                "align": o.align,
                "n_slices": o.n_slices,
                "max_distance_mm": o.max_distance_mm,
                "voxel_mm": o.voxel_mm,
            },
            "warnings": list(self.warnings),
            "seconds": self.seconds,
        }


_GEOMETRY_PROBLEMS = ("watertight", "hole", "winding", "manifold", "not closed", "no positive volume")
"""Words of measurement errors caused by the mesh's surface (not by the ROI definition)."""


def _plain_cut_height(z: np.ndarray, roi: RoiSpec, frame: np.ndarray, axis: str) -> float:
    """The cut height as :mod:`limbscan.measure` defines it, for a mesh it cannot cut."""
    zmin, zmax = float(z.min()), float(z.max())
    if roi.length_mm is not None:
        cut = zmax - float(roi.length_mm)
    elif roi.height_mm is not None:
        cut = float(roi.height_mm)
    elif roi.landmark_mm is not None:
        cut = float((np.asarray(frame) @ np.array([*map(float, roi.landmark_mm), 1.0]))[2])
    else:
        cut = 0.0 if axis == "base-normal" else zmin
    return max(cut, zmin)


def _ref_roi(
    ref: trimesh.Trimesh, options: CompareOptions, warnings: list[str]
) -> tuple[np.ndarray, float, Measurements | None, RoiSpec]:
    """Frame, cut height, measurements of the reference ROI, and the ROI to apply to the
    test (the same plane, as a height in the reference's axial frame).

    A reference whose ROI cannot be closed (holes, open rim inside the ROI) still gives
    the surface metrics: the cut height is then taken from the ROI definition and
    VErel/perimeters are left out with a warning. ROI definitions that do not fit the
    reference (longer than the limb, above its distal end) are errors."""
    frame = limb_frame(ref, options.axis)
    try:
        cut = cut_roi_axial(ref, options.roi, options.axis, frame)
        ref_m = measure_cut(cut, options.n_slices, options.axis)
    except InputError as exc:
        if not any(word in exc.message for word in _GEOMETRY_PROBLEMS):
            raise InputError(f"REF: {exc.message}", exc.hint) from exc
        warnings.append(
            f"reference ROI volume and perimeters not measurable ({exc.message}); surface metrics only "
            "-- close the reference's holes, or choose an ROI (--roi-length, --roi-height, --landmark) "
            "that ends below its open rim"
        )
        z = trimesh.transform_points(ref.vertices, frame)[:, 2]
        return frame, _plain_cut_height(z, options.roi, frame, options.axis), None, RoiSpec()
    whole = cut.n_cap_faces == 0
    test_roi = RoiSpec() if whole else RoiSpec(height_mm=cut.cut_height_mm)
    return frame, cut.cut_height_mm, ref_m, test_roi


def compare_meshes(
    test: trimesh.Trimesh,
    ref: trimesh.Trimesh,
    options: CompareOptions | None = None,
    test_name: str = "TEST",
    ref_name: str = "REF",
    scale_options: tuple[str, str] | None = ("--test-scale", "--ref-scale"),
) -> Comparison:
    """Align ``test`` onto ``ref`` (unless ``options.align`` is False) and compute every
    accuracy figure of the paper inside the reference's ROI."""
    options = options or CompareOptions()
    t0 = time.perf_counter()
    check_units(test, ref, test_name, ref_name, scale_options)
    warnings: list[str] = []
    reg = register(test, ref, voxel_mm=options.voxel_mm) if options.align else identity_registration()
    warnings.extend(reg.warnings)
    aligned = test.copy()
    if options.align:
        aligned.apply_transform(reg.transform)

    frame, cut_h, ref_m, test_roi = _ref_roi(ref, options, warnings)
    tol = 1e-6 * max(float(np.ptp(ref.vertices, axis=0).max()), 1.0)
    ref_mask = trimesh.transform_points(ref.vertices, frame)[:, 2] >= cut_h - tol
    # The test ROI is the part above the same plane; when the whole reference is the ROI,
    # the test's ROI is its whole part above the base (base-normal) or all of it.
    whole_ref = ref_m is not None and ref_m.cap_area_cm2 == 0.0
    test_cut = (0.0 if options.axis == "base-normal" else -np.inf) if whole_ref else cut_h - tol
    test_mask = trimesh.transform_points(aligned.vertices, frame)[:, 2] >= test_cut
    if not test_mask.any():
        raise InputError(
            f"{test_name}: no part of the (aligned) test mesh lies in the reference's ROI "
            f"(above height {cut_h:.1f} mm)",
            "check that both meshes show the same limb, or drop --no-align",
        )
    try:
        surf = surface_metrics(aligned, ref, ref_mask, test_mask, options.max_distance_mm)
    except ValueError as exc:
        raise InputError(
            f"{test_name} vs {ref_name}: {exc}",
            "the meshes do not overlap: align them (drop --no-align) or check the files",
        ) from exc
    if surf.metrics.matched_fraction < MIN_MATCHED:
        warnings.append(
            f"only {100 * surf.metrics.matched_fraction:.1f}% of the reference ROI found the "
            f"test surface within {options.max_distance_mm:g} mm (holes or a shorter test mesh); "
            "the metrics cover the matched part only"
        )

    test_m: Measurements | None = None
    v_err: float | None = None
    per_err: list[float] = []
    if ref_m is not None:
        try:
            cut_t = cut_roi_axial(aligned, test_roi, options.axis, frame)
            whole_t = measure_cut(cut_t, 1, options.axis)
            heights = [s.height_mm for s in ref_m.slices]
            slices_t = slice_perimeters(aligned, heights, options.axis, frame)
            test_m = Measurements(
                volume_ml=whole_t.volume_ml,
                surface_area_cm2=whole_t.surface_area_cm2,
                roi_length_mm=whole_t.roi_length_mm,
                slices=slices_t,
                cut_height_mm=whole_t.cut_height_mm,
                distal_height_mm=whole_t.distal_height_mm,
                cap_area_cm2=whole_t.cap_area_cm2,
                axis=options.axis,
                frame=np.asarray(frame).tolist(),
            )
            v_err = 100.0 * (test_m.volume_ml - ref_m.volume_ml) / ref_m.volume_ml
            per_err = [
                100.0 * (t.perimeter_mm - r.perimeter_mm) / r.perimeter_mm
                for t, r in zip(slices_t, ref_m.slices, strict=True)
            ]
        except InputError as exc:
            warnings.append(f"test volume/perimeters not measurable: {exc.one_line()}")
    comp = Comparison(
        test_name,
        ref_name,
        options,
        reg,
        surf,
        ref_m,
        test_m,
        v_err,
        per_err,
        warnings,
        aligned,
        ref,
        frame,
        cut_h,
    )
    comp.seconds = time.perf_counter() - t0
    for w in warnings:
        log.warning("%s", w)
    return comp


def compare_files(
    test_path: Path,
    ref_path: Path,
    options: CompareOptions | None = None,
    test_scale: float = 1.0,
    ref_scale: float = 1.0,
) -> Comparison:
    """:func:`compare_meshes` on two mesh files."""
    test = load_mesh(test_path, "TEST", test_scale)
    ref = load_mesh(ref_path, "REF", ref_scale)
    return compare_meshes(test, ref, options, str(test_path), str(ref_path))


def deviation_mesh(comp: Comparison, limit_mm: float | None = None) -> trimesh.Trimesh:
    """The aligned test mesh coloured by its signed distance to the reference (blue
    inside, red outside, white on it; ``limit_mm`` saturates the colours, default the
    Hausdorff threshold; grey outside the ROI), the distance (mm, NaN outside the ROI)
    kept as the vertex property ``deviation_mm`` of a PLY file."""
    import matplotlib

    if limit_mm is None:
        limit_mm = max(abs(th.limit) for th in ACCURACY_THRESHOLDS if th.key == "hausdorff_mm")
    d = np.asarray(comp.surface.test_signed_mm, np.float64)
    rgba = matplotlib.colormaps["coolwarm"](np.clip(np.nan_to_num(d) / limit_mm, -1.0, 1.0) * 0.5 + 0.5)
    rgba[~np.isfinite(d)] = (0.55, 0.55, 0.55, 1.0)
    mesh = comp.test_aligned.copy()
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=(255 * rgba).round().astype(np.uint8))
    mesh.vertex_attributes["deviation_mm"] = d.astype(np.float32)
    return mesh
