"""Repeatability of N repeated scans of one limb (paper 2.2.4).

The medoid repeat (smallest summed distance to the others) is the reference; the
signed radial distances from each medoid vertex to every other repeat give
per-vertex SD, IQR and P95, and, pooled over all vertices and repeats, the global
SD from which MDC95 = 1.96·√2·SD. Volumes and perimeters of the repeats give the
bias (against a reference mesh, when given) and MDC in %."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from limbscan.logs import progress
from limbscan.measure.roi import roi_vertex_mask
from limbscan.validation.metrics import Surface, radial_errors
from limbscan.validation.registration import Registration, identity_registration, register

log = logging.getLogger(__name__)

MDC_FACTOR = 1.96 * math.sqrt(2.0)
"""MDC95 = 1.96·√2·SD (two measurements, 95 % confidence)."""


def mdc95(sd: float) -> float:
    """Minimal detectable change at 95 % confidence from a standard deviation."""
    return MDC_FACTOR * sd


@dataclass
class SurfaceRepeatability:
    medoid_index: int
    summed_distance_mm: list[float]
    """Per repeat: summed mean surface distance to the other repeats (medoid = smallest)."""
    pooled_sd_mm: float
    mdc_mm: float
    per_vertex_sd_mm: np.ndarray
    per_vertex_iqr_mm: np.ndarray
    per_vertex_p95_mm: np.ndarray
    """95th percentile of the absolute distance over repeats, per medoid vertex."""
    matched_fraction: float
    registrations: list[Registration] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        def stats(a: np.ndarray) -> dict[str, float]:
            a = a[np.isfinite(a)]
            return (
                {
                    "mean": float(a.mean()),
                    "median": float(np.median(a)),
                    "p95": float(np.percentile(a, 95)),
                    "max": float(a.max()),
                }
                if len(a)
                else {}
            )

        return {
            "medoid_index": self.medoid_index,
            "summed_distance_mm": self.summed_distance_mm,
            "pooled_sd_mm": self.pooled_sd_mm,
            "mdc_mm": self.mdc_mm,
            "per_vertex_sd_mm": stats(self.per_vertex_sd_mm),
            "per_vertex_iqr_mm": stats(self.per_vertex_iqr_mm),
            "per_vertex_p95_mm": stats(self.per_vertex_p95_mm),
            "matched_fraction": self.matched_fraction,
            "registrations": [r.to_json() for r in self.registrations],
        }


def medoid(meshes: list[trimesh.Trimesh], n_points: int = 4000, seed: int = 0) -> tuple[int, list[float]]:
    """Index of the medoid mesh and each mesh's summed distance to the others, the
    distance between two meshes being the symmetric mean closest-point distance of
    ``n_points`` surface samples."""
    n = len(meshes)
    origin = meshes[0].bounds.mean(axis=0)
    surfaces = [Surface(m, origin) for m in meshes]
    samples = [
        np.asarray(trimesh.sample.sample_surface(m, n_points, seed=seed + i)[0]) for i, m in enumerate(meshes)
    ]
    dist = np.zeros((n, n))
    for i in progress(range(n), "medoid"):
        for j in range(n):
            if i != j:
                dist[i, j] = surfaces[j].distance(samples[i]).mean()
    sym = 0.5 * (dist + dist.T)
    summed = sym.sum(axis=1)
    return int(np.argmin(summed)), [float(s) for s in summed]


def _row_iqr_p95(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: IQR of the values and P95 of their absolute values, ignoring NaN
    (vectorised for complete rows; ``np.nanpercentile`` loops over rows)."""
    iqr = np.empty(len(d))
    p95 = np.empty(len(d))
    full = np.isfinite(d).all(axis=1)
    for rows, pct in ((full, np.percentile), (~full, np.nanpercentile)):
        if rows.any():
            q = pct(d[rows], [25, 75], axis=1)
            iqr[rows] = q[1] - q[0]
            p95[rows] = pct(np.abs(d[rows]), 95, axis=1)
    return iqr, p95


def surface_repeatability(
    meshes: list[trimesh.Trimesh], align: bool = True, max_distance_mm: float = 10.0,
    region: Callable[[trimesh.Trimesh], np.ndarray] | None = None,
) -> tuple[SurfaceRepeatability, list[trimesh.Trimesh]]:
    """Per-vertex and pooled repeatability of ``meshes`` (at least 3 repeats).

    With ``align`` the repeats are first registered onto the first one, and again onto
    the medoid. ``region`` (medoid -> boolean per vertex, e.g. its ROI) restricts the
    figures to those medoid vertices; the others get NaN. Returns the result and the
    (aligned) meshes."""
    if len(meshes) < 3:
        raise ValueError("repeatability needs at least 3 repeated meshes")
    work = [m.copy() for m in meshes]
    if align:
        for m in progress(work[1:], "align to first repeat"):
            m.apply_transform(register(m, work[0]).transform)
    idx, summed = medoid(work)
    ref = work[idx]
    regs: list[Registration] = []
    for i, m in enumerate(work):
        if i == idx or not align:
            regs.append(identity_registration())
            continue
        r = register(m, ref, coarse=False)  # already roughly aligned to the first repeat
        m.apply_transform(r.transform)
        regs.append(r)
    origin = ref.bounds.mean(axis=0)
    inside = np.ones(len(ref.vertices), bool) if region is None else np.asarray(region(ref), bool)
    pts = np.asarray(ref.vertices, dtype=np.float64)[inside]
    nrm = np.asarray(ref.vertex_normals, dtype=np.float64)[inside]
    cols = []
    for i, m in enumerate(progress(work, "distances from the medoid")):
        if i == idx:
            continue
        cols.append(radial_errors(pts, nrm, Surface(m, origin), max_distance_mm).signed_mm)
    d = np.stack(cols, axis=1)  # vertices x (N-1)
    finite = np.isfinite(d)
    enough = finite.sum(axis=1) >= 2
    sd, iqr, p95 = (np.full(len(ref.vertices), np.nan) for _ in range(3))
    if enough.any():
        de = d[enough]
        rows = np.flatnonzero(inside)[enough]  # medoid vertex of each evaluated row
        sd[rows] = np.nanstd(de, axis=1, ddof=1)
        iqr[rows], p95[rows] = _row_iqr_p95(de)
    pooled = d[finite]
    pooled_sd = float(np.std(pooled, ddof=1)) if len(pooled) > 1 else float("nan")
    result = SurfaceRepeatability(
        medoid_index=idx,
        summed_distance_mm=summed,
        pooled_sd_mm=pooled_sd,
        mdc_mm=mdc95(pooled_sd),
        per_vertex_sd_mm=sd,
        per_vertex_iqr_mm=iqr,
        per_vertex_p95_mm=p95,
        matched_fraction=float(finite.mean()) if finite.size else 0.0,
        registrations=regs,
    )
    return result, work


def errors_bias_and_mdc(errors_pct: list[float]) -> dict[str, float | None]:
    """Bias (mean) and MDC95 = 1.96·√2·SD of per-scan relative errors in %."""
    e = np.asarray([x for x in errors_pct if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(e) < 2:
        return {"bias_pct": float(e.mean()) if len(e) else None, "mdc_pct": None, "sd_pct": None}
    sd = float(np.std(e, ddof=1))
    return {"bias_pct": float(e.mean()), "mdc_pct": mdc95(sd), "sd_pct": sd}


def bias_and_mdc(values: list[float], reference: float | None) -> dict[str, float | None]:
    """Bias and MDC95 in % of a measurement repeated N times.

    With a reference value: relative errors e_i = 100·(v_i - ref)/ref, bias = mean(e),
    MDC = 1.96·√2·SD(e). Without: bias is None and MDC = 1.96·√2·SD(v)/mean(v)·100."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(v) < 2:
        return {
            "bias_pct": None,
            "mdc_pct": None,
            "sd_pct": None,
            "mean": float(v.mean()) if len(v) else None,
        }
    if reference:
        e = 100.0 * (v - reference) / reference
        sd = float(np.std(e, ddof=1))
        return {
            "bias_pct": float(e.mean()),
            "mdc_pct": mdc95(sd),
            "sd_pct": sd,
            "mean": float(v.mean()),
            "mean_difference": float((v - reference).mean()),
            "min_difference": float((v - reference).min()),
            "max_difference": float((v - reference).max()),
        }
    sd = float(np.std(v, ddof=1) / v.mean() * 100.0)
    return {"bias_pct": None, "mdc_pct": mdc95(sd), "sd_pct": sd, "mean": float(v.mean())}


def roi_region(options: Any, warnings: list[str]) -> Callable[[trimesh.Trimesh], np.ndarray]:
    """``region`` for :func:`surface_repeatability`: the medoid's vertices inside the ROI
    of ``options`` (a ``CompareOptions``); all of them, with a warning appended to
    ``warnings``, when the ROI does not fit the medoid."""
    from limbscan.errors import InputError

    def in_roi(med: trimesh.Trimesh) -> np.ndarray:
        try:
            return roi_vertex_mask(med, options.roi, options.axis)
        except InputError as exc:
            warnings.append(f"surface repeatability over the whole medoid: {exc.one_line()}")
            return np.ones(len(med.vertices), bool)

    return in_roi


@dataclass
class Repeatability:
    """Everything ``limbscan repeatability`` reports."""

    names: list[str]
    surface: SurfaceRepeatability
    medoid: trimesh.Trimesh
    volumes_ml: list[float | None]
    perimeters_mm: list[float | None]
    """Mean perimeter over the slices, per repeat."""
    volume: dict[str, float | None]
    perimeter: dict[str, float | None]
    reference_name: str | None
    reference_volume_ml: float | None
    reference_perimeter_mm: float | None
    warnings: list[str]

    def figures(self) -> dict[str, Any]:
        return {
            "pooled_sd_mm": self.surface.pooled_sd_mm,
            "mdc_mm": self.surface.mdc_mm,
            "volume_bias_pct": self.volume.get("bias_pct"),
            "volume_mdc_pct": self.volume.get("mdc_pct"),
            "perimeter_bias_pct": self.perimeter.get("bias_pct"),
            "perimeter_mdc_pct": self.perimeter.get("mdc_pct"),
        }

    def to_json(self) -> dict[str, Any]:
        from limbscan.validation.thresholds import REPEAT_THRESHOLDS, evaluate

        return {
            "repeats": self.names,
            "medoid": self.names[self.surface.medoid_index],
            "reference": self.reference_name,
            "figures": self.figures(),
            "checks": evaluate(self.figures(), REPEAT_THRESHOLDS),
            "surface": self.surface.to_json(),
            "volumes_ml": self.volumes_ml,
            "mean_perimeters_mm": self.perimeters_mm,
            "reference_volume_ml": self.reference_volume_ml,
            "reference_mean_perimeter_mm": self.reference_perimeter_mm,
            "volume": self.volume,
            "perimeter": self.perimeter,
            "warnings": self.warnings,
        }


def repeatability(
    meshes: list[trimesh.Trimesh],
    names: list[str],
    reference: trimesh.Trimesh | None = None,
    reference_name: str | None = None,
    options: Any = None,
) -> Repeatability:
    """Surface repeatability (medoid, per-vertex SD/IQR/P95, pooled SD, MDC) inside the ROI
    of the medoid, plus volume and perimeter bias/MDC of repeated scans.

    ``options`` is a :class:`limbscan.validation.accuracy.CompareOptions` (ROI, axis,
    slices, alignment). Volumes and perimeters are measured like ``limbscan compare``:
    against ``reference`` when given (bias and MDC of the relative errors), else
    against the medoid's ROI (MDC of the values relative to their mean, no bias)."""
    from limbscan.errors import InputError
    from limbscan.validation.accuracy import CompareOptions, compare_meshes

    opts: CompareOptions = options or CompareOptions()
    warnings: list[str] = []

    surf, aligned = surface_repeatability(meshes, align=opts.align, max_distance_mm=opts.max_distance_mm,
                                          region=roi_region(opts, warnings))
    med = aligned[surf.medoid_index]
    base, base_name = (reference, reference_name or "reference") if reference is not None else (med, "medoid")
    volumes: list[float | None] = []
    perims: list[float | None] = []
    ref_vol: float | None = None
    ref_per: float | None = None
    vol_errors: list[float] = []
    per_errors: list[float] = []
    for name, m in progress(list(zip(names, aligned, strict=True)), "volumes and perimeters"):
        try:
            comp = compare_meshes(
                m, base, opts if reference is not None else _no_align(opts), name, base_name, None
            )
        except InputError as exc:
            warnings.append(f"{name}: not compared: {exc.one_line()}")
            volumes.append(None)
            perims.append(None)
            continue
        warnings.extend(f"{name}: {w}" for w in comp.warnings)
        tm, rm = comp.test_measurements, comp.ref_measurements
        volumes.append(tm.volume_ml if tm else None)
        perims.append(float(np.mean([s.perimeter_mm for s in tm.slices])) if tm else None)
        fig = comp.figures()
        if fig["volume_error_pct"] is not None:
            vol_errors.append(fig["volume_error_pct"])
        if fig["perimeter_error_pct"] is not None:
            per_errors.append(fig["perimeter_error_pct"])
        if rm is not None:
            ref_vol = rm.volume_ml
            ref_per = float(np.mean([s.perimeter_mm for s in rm.slices]))
    have_ref = reference is not None
    if have_ref:
        vol = {
            **bias_and_mdc([v for v in volumes if v is not None], ref_vol),
            **errors_bias_and_mdc(vol_errors),
        }
        known = [p for p in perims if p is not None]
        per = {"mean": float(np.mean(known)) if known else None, **errors_bias_and_mdc(per_errors)}
    else:
        vol = bias_and_mdc([v for v in volumes if v is not None], None)
        per = bias_and_mdc([p for p in perims if p is not None], None)
    return Repeatability(
        names,
        surf,
        med,
        volumes,
        perims,
        vol,
        per,
        reference_name if have_ref else None,
        ref_vol if have_ref else None,
        ref_per if have_ref else None,
        warnings,
    )


def _no_align(opts: Any) -> Any:
    from dataclasses import replace

    return replace(opts, align=False)
