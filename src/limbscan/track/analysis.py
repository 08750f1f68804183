"""Follow one limb over a series of scans: align, measure on fixed planes, compare.

Every scan is moved onto the reference scan (:mod:`limbscan.track.align`) and measured
in the *reference's* axial frame on the reference's planes: the ROI is cut at the
reference's cut height and the levels lie at fixed distances from the reference's
distal end, so a limb that grows or shrinks is measured on the same anatomy each time.
The change map is the signed distance from each reference vertex along its outward
normal to the scan's surface (+ = the scan lies outside: growth)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from limbscan.config import from_dict
from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.logs import progress
from limbscan.measure.frame import Axis, _to_frame
from limbscan.measure.levels import level_height, measure_levels, point_height
from limbscan.measure.roi import cut_roi_axial, distal_height
from limbscan.track.align import align_in_plane, align_to_band, band_mesh
from limbscan.track.mdc import PROJECT_MDC, SETTLING_MINUTES, SOCK_PLY_VOLUME_PCT, Mdc, sock_ply, verdict
from limbscan.track.series import Scan
from limbscan.validation.metrics import Surface, radial_errors
from limbscan.validation.registration import Registration, identity_registration

log = logging.getLogger(__name__)

BAND_RMSE_WARN_MM = 0.5
"""A proximal band that fits an aligned scan worse than this (RMS) is warned about."""
WHOLE_ROI_SLACK_MM = 1.0
"""A scan whose lowest point lies at most this far below the reference's cut is not
cut when the reference's ROI is its whole mesh (the aligned bases differ slightly)."""


ALIGN_MODES = ("plane", "full", "none")


@dataclass(frozen=True)
class TrackOptions:
    align: str | None = None
    """plane, full or none (:mod:`limbscan.track.align`); None: plane for the base-normal
    axis, full for the principal axis."""
    reference: int = 0
    """Index (in date order) of the scan the others are aligned to and compared with."""
    roi: RoiSpec | None = None
    """ROI of the reference (None: the reference work folder's, else the whole limb)."""
    axis: Axis = "base-normal"
    levels_mm: tuple[float, ...] | None = None
    """Level distances from the reference's distal end (None: the named levels of the
    reference work folder's ``roi.levels``, else every ~1/5 of the ROI)."""
    band_fraction: float = 0.3
    """The alignment band reaches this fraction of the ROI length above the cut."""
    max_distance_mm: float = 10.0
    """Change-map distances beyond this count as unmatched."""
    mdc: Mdc = PROJECT_MDC


@dataclass(frozen=True)
class Change:
    delta: float | None
    pct: float | None
    mdc_pct: float
    verdict: str | None

    def to_json(self) -> dict[str, Any]:
        return {"delta": self.delta, "pct": self.pct, "mdc_pct": self.mdc_pct,
                "verdict": self.verdict}


@dataclass
class ScanResult:
    scan: Scan
    registration: Registration
    figures: dict[str, float | None]
    """volume_ml, roi_volume_ml, roi_length_mm and per level perimeter_/width_ml_/width_ap_."""
    aligned: trimesh.Trimesh
    vs_previous: dict[str, Change] = field(default_factory=dict)
    vs_reference: dict[str, Change] = field(default_factory=dict)
    change_mm: np.ndarray | None = None
    """Per reference vertex (NaN outside the ROI or unmatched); None for the reference."""
    map_stats: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


@dataclass
class Track:
    results: list[ScanResult]
    reference_index: int
    reference: trimesh.Trimesh
    frame: np.ndarray
    """The reference's axial frame (4x4, reference coordinates -> axial)."""
    cut_height_mm: float
    distal_height_mm: float
    levels: list[tuple[str, float]]
    """(name, height in the axial frame)."""
    align: str
    """The alignment mode used: plane, full or none."""
    band_top_mm: float
    roi_mask: np.ndarray
    options: TrackOptions
    warnings: list[str]
    seconds: float = 0.0


def _vertex_area(mesh: trimesh.Trimesh) -> np.ndarray:
    area = np.zeros(len(mesh.vertices))
    np.add.at(area, mesh.faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    return area


def default_levels(roi_length_mm: float) -> tuple[float, ...]:
    """Distances from the distal end every ~1/5 of the ROI, rounded to 5 mm."""
    step = max(5.0, 5.0 * round(roi_length_mm / 25.0))
    return tuple(float(d) for d in np.arange(step, roi_length_mm - 0.5 * step + 1e-9, step))


def _roi_volume(mesh_ax: trimesh.Trimesh, cut_height: float, whole: bool, frame_id: np.ndarray,
                axis: Axis) -> float | None:
    zmin = float(mesh_ax.vertices[:, 2].min())
    if whole and zmin >= cut_height - WHOLE_ROI_SLACK_MM:
        return float(mesh_ax.volume) / 1000.0 if mesh_ax.is_watertight else None
    if zmin >= cut_height:
        raise InputError(f"the scan ends {zmin - cut_height:.1f} mm above the reference's ROI cut",
                         "use a shorter ROI (--roi-length) that every scan holds")
    cut = cut_roi_axial(mesh_ax, RoiSpec(height_mm=cut_height), axis, frame=frame_id)
    return float(cut.mesh.volume) / 1000.0


def _measure(aligned: trimesh.Trimesh, track: Track, whole: bool
             ) -> tuple[dict[str, float | None], list[str]]:
    mesh_ax = _to_frame(aligned, track.frame)
    fig: dict[str, float | None] = {
        "volume_ml": float(aligned.volume) / 1000.0 if aligned.is_watertight else None}
    warnings: list[str] = []
    try:
        fig["roi_volume_ml"] = _roi_volume(mesh_ax, track.cut_height_mm, whole, np.eye(4),
                                           track.options.axis)
    except InputError as exc:
        fig["roi_volume_ml"] = None
        warnings.append(f"no ROI volume: {exc.one_line()}")
    distal = distal_height(mesh_ax)
    fig["roi_length_mm"] = distal - track.cut_height_mm
    for name, h in track.levels:
        try:
            lv = measure_levels(mesh_ax, [(name, h)], distal)[0]
            vals: tuple[float | None, ...] = (lv.perimeter_mm, lv.width_ml_mm, lv.width_ap_mm)
        except InputError as exc:
            vals = (None, None, None)
            warnings.append(f"level {name}: {exc.one_line()}")
        for key, v in zip(("perimeter", "width_ml", "width_ap"), vals, strict=True):
            fig[f"{key}_{name}_mm"] = v
    return fig, warnings


def _changes(now: dict[str, float | None], then: dict[str, float | None], mdc: Mdc) -> dict[str, Change]:
    out = {}
    for key, v in now.items():
        if key == "roi_length_mm":
            continue
        w = then.get(key)
        m = mdc.volume_pct if "volume" in key else mdc.perimeter_pct
        if v is None or w is None or w == 0:
            out[key] = Change(None, None, m, None)
            continue
        pct = 100.0 * (v - w) / w
        out[key] = Change(v - w, pct, m, verdict(pct, m))
    return out


def _map_stats(ref: trimesh.Trimesh, d: np.ndarray, frame: np.ndarray, mdc_mm: float,
               area: np.ndarray) -> dict[str, Any]:
    ok = np.isfinite(d)
    if not ok.any():
        return {"matched_fraction": 0.0}
    vals = d[ok]
    pts = np.asarray(ref.vertices)
    i_max = int(np.nanargmax(d))
    i_min = int(np.nanargmin(d))
    i_peak = i_max if abs(d[i_max]) >= abs(d[i_min]) else i_min
    heights = trimesh.transform_points(pts, frame)[:, 2]
    a = area[ok]
    return {
        "mean_mm": float(vals.mean()), "median_mm": float(np.median(vals)),
        "p05_mm": float(np.percentile(vals, 5)), "p95_mm": float(np.percentile(vals, 95)),
        "max_mm": float(d[i_max]), "min_mm": float(d[i_min]),
        "peak_mm": float(d[i_peak]), "peak_at_mm": pts[i_peak].tolist(),
        "peak_height_mm": float(heights[i_peak]),
        "area_beyond_mdc_pct": float(100.0 * a[np.abs(vals) > mdc_mm].sum() / a.sum()),
        "matched_fraction": float(ok.sum() / len(d)),
    }


def _setup(scans: list[Scan], options: TrackOptions, warnings: list[str]) -> Track:
    k = options.reference
    if not 0 <= k < len(scans):
        raise InputError(f"--reference {k + 1} is not a scan of the series (1 to {len(scans)})",
                         "give the reference's position in date order, 1 = the earliest")
    ref_scan = scans[k]
    ref = ref_scan.mesh
    spec = from_dict(RoiSpec, ref_scan.info.get("roi_spec"), f"{ref_scan.source}: roi_spec")
    roi = options.roi if options.roi is not None else spec
    try:
        cut = cut_roi_axial(ref, roi, options.axis)
    except InputError as exc:
        raise InputError(f"reference {ref_scan.label}: {exc.message}", exc.hint) from exc
    frame = np.asarray(cut.frame, dtype=np.float64)
    length = cut.distal_height_mm - cut.cut_height_mm
    named = spec.named_levels() if options.levels_mm is None else []
    if named:
        levels = [(n, level_height(v, cut.distal_height_mm) if isinstance(v, float)
                   else point_height(v, frame)) for n, v in named]
    else:
        dists = options.levels_mm if options.levels_mm is not None else default_levels(length)
        levels = [(f"d{d:g}", level_height(d, cut.distal_height_mm)) for d in dists]
    for n, h in levels:
        if not cut.cut_height_mm < h < cut.distal_height_mm:
            raise InputError(f"level {n} ({cut.distal_height_mm - h:.1f} mm from the distal end) "
                             f"lies outside the reference's ROI (0 to {length:.1f} mm)",
                             f"give --levels between 0 and {length:.0f} mm")
    z = trimesh.transform_points(ref.vertices, frame)[:, 2]
    subjects = {s.info.get("subject") for s in scans} - {None}
    if len(subjects) > 1:
        warnings.append(f"the scans name different subjects ({', '.join(sorted(map(str, subjects)))}): "
                        "a series should follow one limb")
    for s in scans:
        doff = s.spec.minutes_since_doffing
        if doff is not None and doff < SETTLING_MINUTES:
            warnings.append(f"{s.label}: scanned {doff:g} min after doffing: the limb's volume is "
                            f"still rising (95 % of the 2-11 % rise comes within {SETTLING_MINUTES:g} "
                            "min); compare scans taken at the same time after doffing")
    align = options.align or ("plane" if options.axis == "base-normal" else "full")
    if align not in ALIGN_MODES:
        raise InputError(f"unknown alignment '{align}'", f"use one of {', '.join(ALIGN_MODES)}")
    if align == "plane" and options.axis != "base-normal":
        raise InputError("--align plane needs meshes in the marker frame (--axis base-normal)",
                         "use --align full for meshes without a base")
    return Track([], k, ref, frame, cut.cut_height_mm, cut.distal_height_mm, levels, align,
                 cut.cut_height_mm + options.band_fraction * length, z >= cut.cut_height_mm - 1e-6,
                 options, warnings)


def track_series(scans: list[Scan], options: TrackOptions | None = None) -> Track:
    """Align every scan onto the reference, measure it on the reference's planes, and
    compare it with the previous scan and the reference (changes, MDC verdicts, map)."""
    t0 = time.perf_counter()
    opts = options or TrackOptions()
    track = _setup(scans, opts, [])
    ref = track.reference
    whole = bool(track.roi_mask.all())
    band = band_mesh(ref, track.frame, track.band_top_mm) if track.align != "none" else None
    origin = ref.bounds.mean(axis=0)
    pts = np.asarray(ref.vertices)[track.roi_mask]
    nrm = np.asarray(ref.vertex_normals)[track.roi_mask]
    area = _vertex_area(ref)
    for i, scan in enumerate(progress(scans, "track: align and measure")):
        if i == track.reference_index or band is None:
            reg = identity_registration()
        elif track.align == "plane":
            reg = align_in_plane(scan.mesh, band)
        else:
            reg = align_to_band(scan.mesh, band)
        aligned = scan.mesh.copy()
        aligned.apply_transform(reg.transform)
        fig, warns = _measure(aligned, track, whole)
        res = ScanResult(scan, reg, fig, aligned, warnings=[*reg.warnings, *warns])
        if reg.coarse != "none" and reg.inlier_rmse_mm > BAND_RMSE_WARN_MM:
            res.warnings.append(
                f"the proximal band fits this scan with RMSE {reg.inlier_rmse_mm:.2f} mm "
                f"(> {BAND_RMSE_WARN_MM:g}): the band changed, or the alignment missed"
                + (" a tilt or height change (try --align full)" if track.align == "plane" else "")
                + "; check the change map")
        if i != track.reference_index:
            d = np.full(len(ref.vertices), np.nan)
            d[track.roi_mask] = radial_errors(pts, nrm, Surface(aligned, origin),
                                              opts.max_distance_mm).signed_mm
            res.change_mm = d
            res.map_stats = _map_stats(ref, d, track.frame, opts.mdc.surface_mm, area)
        track.results.append(res)
    base = track.results[track.reference_index].figures
    for i, res in enumerate(track.results):
        if i != track.reference_index:
            res.vs_reference = _changes(res.figures, base, opts.mdc)
        if i:
            res.vs_previous = _changes(res.figures, track.results[i - 1].figures, opts.mdc)
        track.warnings.extend(f"{res.scan.label}: {w}" for w in res.warnings)
    track.seconds = time.perf_counter() - t0
    return track


def summary_rows(track: Track) -> list[dict[str, Any]]:
    """One row per scan (the CSV's columns)."""
    rows = []
    for i, r in enumerate(track.results):
        s = r.scan
        row: dict[str, Any] = {
            "scan": i + 1, "label": s.label, "date": s.spec.date_text,
            "reference": int(i == track.reference_index),
            "minutes_since_doffing": s.spec.minutes_since_doffing, "sock_ply": s.spec.sock_ply,
            **r.figures,
        }
        for tag, changes in (("prev", r.vs_previous), ("ref", r.vs_reference)):
            for key in ("roi_volume_ml", "volume_ml"):
                c = changes.get(key)
                q = key.removesuffix("_ml")
                row[f"{q}_change_{tag}_ml"] = c.delta if c else None
                row[f"{q}_change_{tag}_pct"] = c.pct if c else None
                row[f"{q}_verdict_{tag}"] = c.verdict if c else None
            row[f"sock_ply_change_{tag}"] = _ply(changes)
            for name, _ in track.levels:
                c = changes.get(f"perimeter_{name}_mm")
                row[f"perimeter_{name}_change_{tag}_pct"] = c.pct if c else None
        for key in ("mean_mm", "p05_mm", "p95_mm", "peak_mm", "peak_height_mm", "area_beyond_mdc_pct"):
            row[f"map_{key}"] = r.map_stats.get(key)
        row["align_fitness"] = r.registration.fitness
        row["align_rmse_mm"] = r.registration.inlier_rmse_mm
        row["source"] = str(s.source)
        rows.append(row)
    return rows


def _ply(changes: dict[str, Change]) -> float | None:
    c = changes.get("roi_volume_ml")
    return None if c is None else sock_ply(c.pct)


def _finite(x: Any) -> Any:
    return None if isinstance(x, float) and not math.isfinite(x) else x


def track_json(track: Track) -> dict[str, Any]:
    """Every figure of the series (``track.json``)."""
    o = track.options
    scans = []
    for i, r in enumerate(track.results):
        s = r.scan
        scans.append({
            "index": i + 1, "label": s.label, "date": s.spec.date_text, "source": str(s.source),
            "work_dir": str(s.work_dir) if s.work_dir else None, "info": s.info,
            "minutes_since_doffing": s.spec.minutes_since_doffing, "sock_ply": s.spec.sock_ply,
            "reference": i == track.reference_index,
            "figures": {k: _finite(v) for k, v in r.figures.items()},
            "vs_previous": {k: c.to_json() for k, c in r.vs_previous.items()},
            "vs_reference": {k: c.to_json() for k, c in r.vs_reference.items()},
            "sock_ply_change_vs_previous": _ply(r.vs_previous),
            "sock_ply_change_vs_reference": _ply(r.vs_reference),
            "change_map": r.map_stats, "alignment": r.registration.to_json(), "warnings": r.warnings,
        })
    return {
        "reference": track.reference_index + 1,
        "axis": o.axis, "alignment": track.align, "frame": track.frame.tolist(),
        "roi": {"cut_height_mm": track.cut_height_mm, "distal_height_mm": track.distal_height_mm,
                "whole_mesh": bool(track.roi_mask.all())},
        "alignment_band_top_mm": track.band_top_mm if track.align != "none" else None,
        "levels": [{"name": n, "height_mm": h, "from_distal_mm": track.distal_height_mm - h}
                   for n, h in track.levels],
        "mdc": o.mdc.to_json(), "sock_ply_volume_pct": SOCK_PLY_VOLUME_PCT,
        "units": {"volume": "mL", "lengths": "mm", "change": "% of the earlier value"},
        "scans": scans, "warnings": track.warnings, "seconds": track.seconds,
    }
