"""``limbscan study``: accuracy, repeatability and reproducibility over a whole study
(paper 2.2.4, Figures 6-7, Tables S1-S4).

The study table lists scans by limb model, modality and repeat, with one reference
mesh per limb model. Every scan is compared with its model's reference; each
(modality, limb model) group of repeats gives the bias and MDC of volume and
perimeter and the surface repeatability; per modality, a one-way ANOVA
(:func:`scipy.stats.f_oneway`) of VErel and of the perimeter error with the limb
model as factor tests reproducibility.

Table formats (CSV with a header row, or YAML)
    Header names are case-insensitive; spaces and hyphens count as underscores.

    ==============  ==========================================  =========
    column          meaning                                     aliases
    ==============  ==========================================  =========
    ``mesh``        mesh path (relative: to the table's folder)  mesh_path, path, mesh_file
    ``limb_model``  limb model / geometry (ANOVA factor)        limb, model
    ``modality``    acquisition modality; ``reference`` marks
                    the row holding a model's reference mesh
    ``repeat``      repeat number or label                      rep
    ``scan``        scan id (optional, default: mesh stem)      name, id
    ``reference``   reference mesh of the row's limb model      reference_mesh, ref
                    (optional)
    ``status``      optional (``limbscan batch`` results):
                    rows whose status is not ok / up to date
                    are skipped
    ==============  ==========================================  =========

    A ``limbscan batch`` results CSV (columns scan, folder, work, status, ...,
    mesh, limb_model, modality, repeat) is accepted as is; give its references with
    ``--reference MODEL=PATH``. A YAML table is ``{scans: [{mesh:, limb_model:,
    modality:, repeat:, scan:}, ...], references: {MODEL: PATH}}``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import yaml
from scipy import stats

from limbscan.errors import InputError
from limbscan.fileio import read_json, write_bytes, write_json, write_text
from limbscan.logs import progress
from limbscan.measure.frame import limb_frame
from limbscan.validation.accuracy import CompareOptions, compare_meshes
from limbscan.validation.meshes import load_mesh
from limbscan.validation.render import box_plots, render_views
from limbscan.validation.repeatability import (
    bias_and_mdc,
    errors_bias_and_mdc,
    roi_region,
    surface_repeatability,
)
from limbscan.validation.thresholds import ACCURACY_THRESHOLDS, BIAS_LIMIT_PCT, MDC_LIMIT_PCT

log = logging.getLogger(__name__)

ALIASES: dict[str, tuple[str, ...]] = {
    "mesh": ("mesh", "mesh_path", "path", "mesh_file"),
    "limb_model": ("limb_model", "limb", "model"),
    "modality": ("modality",),
    "repeat": ("repeat", "rep"),
    "scan": ("scan", "name", "id"),
    "reference": ("reference", "reference_mesh", "ref"),
    "status": ("status",),
}
REQUIRED = ("mesh", "limb_model", "modality", "repeat")
OK_STATUS = ("", "ok", "up to date", "done")
ALPHA = 0.05
CACHE_VERSION = 1
"""Bump when the compare figures change, so cached per-scan results are recomputed."""


@dataclass(frozen=True)
class StudyScan:
    scan: str
    mesh: Path
    limb_model: str
    modality: str
    repeat: str


@dataclass
class StudyTable:
    scans: list[StudyScan]
    references: dict[str, Path]
    skipped: list[str]


def _norm(name: str) -> str:
    return name.strip().lower().replace(" ", "_").replace("-", "_")


def _canonical(row: dict[str, Any], source: Path, line: int) -> dict[str, str]:
    norm = {_norm(str(k)): ("" if v is None else str(v).strip()) for k, v in row.items() if k is not None}
    out: dict[str, str] = {}
    for key, names in ALIASES.items():
        for n in names:
            if n in norm:
                out[key] = norm[n]
                break
    missing = [k for k in REQUIRED if k not in out]
    if missing:
        raise InputError(
            f"{source}: row {line} has no column {', '.join(missing)} (columns: {', '.join(norm)})",
            "the study table needs columns mesh, limb_model, modality, repeat (see limbscan study --help)",
        )
    return out


def load_table(path: Path, references: dict[str, Path] | None = None) -> StudyTable:
    """Read a study table (CSV or YAML; format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"study table {path} does not exist", "give a CSV or YAML file listing the scans")
    base = path.parent
    text = path.read_text(encoding="utf-8")
    refs: dict[str, Path] = {}
    rows: list[dict[str, Any]]
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise InputError(f"{path}: invalid YAML: {' '.join(str(exc).split())[:120]}") from exc
        if not isinstance(data, dict) or not isinstance(data.get("scans"), list):
            raise InputError(f"{path}: a YAML study table needs a 'scans:' list", "see limbscan study --help")
        rows = [r for r in data["scans"] if isinstance(r, dict)]
        for model, p in (data.get("references") or {}).items():
            refs[str(model)] = Path(str(p))
    else:
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames:
            raise InputError(f"{path}: empty study table", "write a header row and one row per scan")
        rows = list(reader)
    scans: list[StudyScan] = []
    skipped: list[str] = []
    seen: set[str] = set()
    for i, row in enumerate(rows, 2):
        r = _canonical(row, path, i)
        status = r.get("status", "").lower()
        if status not in OK_STATUS or not r["mesh"]:
            skipped.append(f"{r.get('scan') or r['mesh'] or f'row {i}'}: status '{status or 'no mesh'}'")
            continue
        mesh = Path(r["mesh"])
        mesh = mesh if mesh.is_absolute() else base / mesh
        if r.get("reference"):
            ref = Path(r["reference"])
            refs.setdefault(r["limb_model"], ref)
        if r["modality"].lower() == "reference":
            refs[r["limb_model"]] = Path(r["mesh"])
            continue
        scan = r.get("scan") or mesh.stem
        if scan in seen:
            scan = f"{scan}-{r['modality']}-{r['limb_model']}-{r['repeat']}"
        if scan in seen:
            raise InputError(f"{path}: scan '{scan}' is listed twice", "give each scan a unique id")
        seen.add(scan)
        scans.append(StudyScan(scan, mesh, r["limb_model"], r["modality"], r["repeat"]))
    for model, p in (references or {}).items():
        refs[model] = Path(p)
    refs = {m: (p if p.is_absolute() else base / p) for m, p in refs.items()}
    if not scans:
        raise InputError(
            f"{path} lists no scans", "write one row per scan (mesh, limb_model, modality, repeat)"
        )
    missing = sorted({s.limb_model for s in scans} - set(refs))
    if missing:
        raise InputError(
            f"{path}: no reference mesh for limb model(s) {', '.join(missing)}",
            "add a row with modality 'reference', a 'reference' column, or --reference MODEL=PATH",
        )
    return StudyTable(scans, refs, skipped)


def _file_key(p: Path) -> list[Any]:
    st = p.stat()
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


def _signature(scan: StudyScan, ref: Path, options: CompareOptions) -> str:
    opts = asdict(options)
    key = [CACHE_VERSION, _file_key(scan.mesh), _file_key(ref), opts]
    blob = json.dumps(key, default=str, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(v: Any) -> str:
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "n/a"
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _csv_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow(["" if v is None else (f"{v:.10g}" if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


def _mean_sd(values: list[float]) -> tuple[float | None, float | None]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return None, None
    return float(np.mean(v)), (float(np.std(v, ddof=1)) if len(v) > 1 else None)


def anova(groups: dict[str, list[float]]) -> dict[str, Any]:
    """One-way ANOVA over the groups with at least 2 finite values (needs 2 groups)."""
    data = {k: [x for x in v if x is not None and math.isfinite(x)] for k, v in groups.items()}
    data = {k: v for k, v in data.items() if len(v) >= 2}
    if len(data) < 2:
        return {"groups": len(data), "F": None, "p": None, "significant": None}
    res = stats.f_oneway(*data.values())
    f, p = float(res.statistic), float(res.pvalue)
    return {
        "groups": len(data),
        "F": f if math.isfinite(f) else None,
        "p": p if math.isfinite(p) else None,
        "significant": (p < ALPHA) if math.isfinite(p) else None,
    }


def run_study(table: StudyTable, out: Path, options: CompareOptions, repeat_min: int = 3) -> dict[str, Any]:
    """Compare every scan, compute repeatability per group and ANOVA per modality, and
    write the tables (CSV + markdown), box plots and ``study.json`` into ``out``."""
    out = Path(out)
    (out / "compare").mkdir(parents=True, exist_ok=True)
    refs: dict[str, trimesh.Trimesh] = {}
    groups: dict[tuple[str, str], list[StudyScan]] = {}
    for s in table.scans:
        groups.setdefault((s.modality, s.limb_model), []).append(s)
    per_scan: dict[str, dict[str, Any]] = {}
    repeat_rows: dict[tuple[str, str], dict[str, Any]] = {}
    warnings: list[str] = list(f"skipped {s}" for s in table.skipped)
    for (modality, model), scans in progress(sorted(groups.items()), "study groups"):
        ref_path = table.references[model]
        if model not in refs:
            refs[model] = load_mesh(ref_path, f"REF {model}")
        ref = refs[model]
        aligned: list[trimesh.Trimesh] = []
        for s in scans:
            try:
                mesh = load_mesh(s.mesh, f"scan {s.scan}")
            except InputError as exc:
                warnings.append(f"{s.scan}: {exc.one_line()}")
                continue
            sig = _signature(s, ref_path, options)
            cache = out / "compare" / f"{_safe(s.scan)}.json"
            result: dict[str, Any] | None = None
            if cache.is_file():
                try:
                    old = read_json(cache)
                    result = old if old.get("signature") == sig else None
                except (OSError, ValueError):
                    result = None
            if result is None:
                try:
                    comp = compare_meshes(mesh, ref, options, str(s.mesh), str(ref_path), None)
                except InputError as exc:
                    warnings.append(f"{s.scan}: {exc.one_line()}")
                    continue
                result = comp.to_json()
                result["signature"] = sig
                write_json(cache, result)
            warnings.extend(f"{s.scan}: {w}" for w in result["warnings"])
            mesh.apply_transform(np.asarray(result["registration"]["transform"], dtype=np.float64))
            aligned.append(mesh)
            per_scan[s.scan] = {
                "scan": s.scan,
                "limb_model": model,
                "modality": modality,
                "repeat": s.repeat,
                "passed": result["passed"],
                **result["figures"],
            }
        rows = [per_scan[s.scan] for s in scans if s.scan in per_scan]
        vol = bias_and_mdc(
            [r["volume_test_ml"] for r in rows if r["volume_test_ml"] is not None],
            rows[0]["volume_ref_ml"] if rows else None,
        )
        vol_e = [r["volume_error_pct"] for r in rows if r["volume_error_pct"] is not None]
        per_e = [r["perimeter_error_pct"] for r in rows if r["perimeter_error_pct"] is not None]
        rep: dict[str, Any] = {
            "modality": modality,
            "limb_model": model,
            "n": len(rows),
            "volume_bias_pct": errors_bias_and_mdc(vol_e)["bias_pct"],
            "volume_mdc_pct": errors_bias_and_mdc(vol_e)["mdc_pct"],
            "perimeter_bias_pct": errors_bias_and_mdc(per_e)["bias_pct"],
            "perimeter_mdc_pct": errors_bias_and_mdc(per_e)["mdc_pct"],
            "volume_ref_ml": rows[0]["volume_ref_ml"] if rows else None,
            "volume_mean_ml": vol.get("mean"),
        }
        if len(aligned) >= repeat_min:
            try:
                group_warnings: list[str] = []
                surf, _ = surface_repeatability(aligned, align=False, max_distance_mm=options.max_distance_mm,
                                                region=roi_region(options, group_warnings))
                warnings.extend(f"{modality}/{model}: {w}" for w in group_warnings)
                sj = surf.to_json()
                sd = surf.per_vertex_sd_mm
                png = render_views(
                    aligned[surf.medoid_index],
                    sd,
                    limb_frame(ref, options.axis),
                    f"{modality} / {model}: per-vertex SD over {len(aligned) - 1} repeats",
                    "SD (mm)",
                    cmap="viridis",
                    vmin=0.0,
                    vmax=max(float(np.nanpercentile(sd, 99)) if np.isfinite(sd).any() else 1.0, 1e-6),
                )
                sd_map = f"sd_map_{_safe(modality)}_{_safe(model)}.png"
                write_bytes(out / sd_map, png)
                rep.update(
                    {
                        "medoid": rows[surf.medoid_index]["scan"],
                        "pooled_sd_mm": surf.pooled_sd_mm,
                        "mdc_mm": surf.mdc_mm,
                        "per_vertex_sd_median_mm": sj["per_vertex_sd_mm"].get("median"),
                        "per_vertex_p95_median_mm": sj["per_vertex_p95_mm"].get("median"),
                        "sd_map": sd_map,
                    }
                )
            except ValueError as exc:
                warnings.append(f"{modality}/{model}: repeatability not computed: {exc}")
        else:
            warnings.append(
                f"{modality}/{model}: {len(aligned)} repeat(s), surface repeatability needs {repeat_min}"
            )
        repeat_rows[(modality, model)] = rep
    if not per_scan:
        raise InputError("no scan of the study could be compared", "see the warnings above")
    return _write_outputs(out, per_scan, repeat_rows, warnings, options)


def _write_outputs(
    out: Path,
    per_scan: dict[str, dict[str, Any]],
    reps: dict[tuple[str, str], dict[str, Any]],
    warnings: list[str],
    options: CompareOptions,
) -> dict[str, Any]:
    scans = list(per_scan.values())
    keys = [
        "scan",
        "limb_model",
        "modality",
        "repeat",
        "passed",
        "mre_mm",
        "rmse_mm",
        "iqr_mm",
        "hausdorff_mm",
        "mae_deg",
        "volume_error_pct",
        "perimeter_error_pct",
        "perimeter_error_max_abs_pct",
        "volume_test_ml",
        "volume_ref_ml",
        "volume_difference_ml",
        "perimeter_difference_mm",
        "icp_fitness",
        "matched_fraction",
    ]
    tables: dict[str, tuple[list[str], list[list[Any]]]] = {}
    tables["scans"] = (keys, [[r.get(k) for k in keys] for r in scans])
    # Accuracy summary (Figure 6): mean (SD) and threshold passes per group.
    acc_h = ["modality", "limb_model", "n"]
    surf_th = [
        t for t in ACCURACY_THRESHOLDS if t.key in ("mre_mm", "rmse_mm", "hausdorff_mm", "iqr_mm", "mae_deg")
    ]
    for t in surf_th:
        acc_h += [f"{t.key} mean", f"{t.key} sd", f"{t.label} pass"]
    acc_rows = []
    for modality, model in sorted(reps):
        rows = [r for r in scans if r["modality"] == modality and r["limb_model"] == model]
        line: list[Any] = [modality, model, len(rows)]
        for t in surf_th:
            m, sd = _mean_sd([r[t.key] for r in rows])
            n_pass = sum(bool(t.passes(r[t.key])) for r in rows)
            line += [m, sd, f"{n_pass}/{len(rows)}"]
        acc_rows.append(line)
    tables["accuracy"] = (acc_h, acc_rows)
    # Tables S1/S2: bias and MDC of volume and perimeter.
    for name, what in (("table_s1_volume", "volume"), ("table_s2_perimeter", "perimeter")):
        h = [
            "modality",
            "limb_model",
            "n",
            "bias_pct",
            "mdc_pct",
            f"|bias| <= {BIAS_LIMIT_PCT:g}%",
            f"MDC < {MDC_LIMIT_PCT:g}%",
        ]
        rows_out = []
        for (modality, model), rep in sorted(reps.items()):
            b, mdc = rep[f"{what}_bias_pct"], rep[f"{what}_mdc_pct"]
            rows_out.append(
                [
                    modality,
                    model,
                    rep["n"],
                    b,
                    mdc,
                    None if b is None else ("yes" if abs(b) <= BIAS_LIMIT_PCT else "no"),
                    None if mdc is None else ("yes" if mdc < MDC_LIMIT_PCT else "no"),
                ]
            )
        tables[name] = (h, rows_out)
    # Table S3: absolute differences.
    h3 = [
        "modality",
        "limb_model",
        "n",
        "volume diff min (mL)",
        "volume diff max (mL)",
        "volume diff mean (mL)",
        "perimeter diff min (mm)",
        "perimeter diff max (mm)",
        "perimeter diff mean (mm)",
    ]
    rows3 = []
    for modality, model in sorted(reps):
        rows = [r for r in scans if r["modality"] == modality and r["limb_model"] == model]
        vd = [r["volume_difference_ml"] for r in rows if r["volume_difference_ml"] is not None]
        pd_ = [r["perimeter_difference_mm"] for r in rows if r["perimeter_difference_mm"] is not None]
        rows3.append(
            [
                modality,
                model,
                len(rows),
                min(vd) if vd else None,
                max(vd) if vd else None,
                float(np.mean(vd)) if vd else None,
                min(pd_) if pd_ else None,
                max(pd_) if pd_ else None,
                float(np.mean(pd_)) if pd_ else None,
            ]
        )
    tables["table_s3_differences"] = (h3, rows3)
    # Table S4: repeatability.
    h4 = [
        "modality",
        "limb_model",
        "n",
        "medoid",
        "pooled_sd_mm",
        "mdc_mm",
        "per_vertex_sd_median_mm",
        "per_vertex_p95_median_mm",
    ]
    tables["table_s4_repeatability"] = (h4, [[rep.get(k) for k in h4] for _, rep in sorted(reps.items())])
    # Reproducibility: one-way ANOVA per modality, limb model as factor.
    ha = ["modality", "metric", "groups", "F", "p", f"significant (p < {ALPHA:g})"]
    rows_a = []
    anova_json: dict[str, Any] = {}
    for modality in sorted({r["modality"] for r in scans}):
        for metric in ("volume_error_pct", "perimeter_error_pct"):
            by_model: dict[str, list[float]] = {}
            for r in scans:
                if r["modality"] == modality:
                    by_model.setdefault(r["limb_model"], []).append(r[metric])
            res = anova(by_model)
            anova_json.setdefault(modality, {})[metric] = res
            sig = None if res["significant"] is None else ("yes" if res["significant"] else "no")
            rows_a.append([modality, metric, res["groups"], res["F"], res["p"], sig])
    tables["anova"] = (ha, rows_a)

    md = ["# limbscan study\n"]
    for name, (header, body) in tables.items():
        write_text(out / f"{name}.csv", _csv_table(header, body))
        write_text(out / f"{name}.md", _md_table(header, body))
        if name != "scans":
            md.append(f"## {name}\n\n{_md_table(header, body)}")
    # Box plots (Figures 6 and 7).
    box: dict[str, dict[str, list[float]]] = {}
    for r in scans:
        g = box.setdefault(f"{r['modality']} / {r['limb_model']}", {})
        for k in keys[5:12]:
            g.setdefault(k, []).append(r[k])
    fig6 = box_plots(
        box,
        [
            ("mre_mm", "MRE (mm)", (-0.25, 0.25)),
            ("rmse_mm", "RMSE (mm)", (1.0,)),
            ("hausdorff_mm", "Hausdorff (mm)", (1.8,)),
            ("iqr_mm", "IQR (mm)", (0.4,)),
            ("mae_deg", "MAE (°)", (4.0,)),
        ],
        "global accuracy (cf. paper Figure 6)",
    )
    fig7 = box_plots(
        box,
        [
            ("volume_error_pct", "volume error (%)", (-1.0, 1.0)),
            ("perimeter_error_pct", "perimeter error (%)", (-1.0, 1.0)),
        ],
        "volume and perimeter errors (cf. paper Figure 7)",
    )
    write_bytes(out / "figure6_accuracy.png", fig6)
    write_bytes(out / "figure7_volume_perimeter.png", fig7)
    md.append("![accuracy](figure6_accuracy.png)\n\n![volume and perimeter](figure7_volume_perimeter.png)\n")
    for rep in reps.values():
        if rep.get("sd_map"):
            md.append(f"![per-vertex SD {rep['modality']} / {rep['limb_model']}]({rep['sd_map']})\n")
    if warnings:
        md.append("## warnings\n\n" + "".join(f"- {w}\n" for w in warnings))
    write_text(out / "study.md", "\n".join(md))
    summary = {
        "scans": scans,
        "groups": [rep for _, rep in sorted(reps.items())],
        "anova": anova_json,
        "warnings": warnings,
        "options": {**asdict(replace(options)), "roi": asdict(options.roi)},
    }
    write_json(out / "study.json", summary)
    return summary
