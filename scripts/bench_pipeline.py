#!/usr/bin/env python3
"""End-to-end benchmark: synthetic scans of every phantom -> limbscan run -> limbscan compare.

Writes ``bench/results.json`` and ``bench/results.md``: per-stage time, total time,
peak memory, and the accuracy figures against the ground truth (MRE, RMSE, IQR,
Hausdorff, MAE, VErel, perimeter error) with pass/fail against the clinical
thresholds. Rendered scans are cached in ``bench/cache/`` (git-ignored).

    .venv/bin/python scripts/bench_pipeline.py --presets ci
    .venv/bin/python scripts/bench_pipeline.py --presets ci video --phantoms tt-conical
    .venv/bin/python scripts/bench_pipeline.py --presets ci --config overrides.yaml --out /tmp/b
    .venv/bin/python scripts/bench_pipeline.py --presets video --duration 30 --phantoms tt-conical

``--config`` lays a YAML file of config overrides over each preset (``limbscan run
--config``), to measure a setting end to end before it goes into a preset (its runs get
work folders of their own, so a scan's runs with and without it sit side by side).
``--duration`` renders shorter video paths (e.g. 30 s instead of the ``video`` preset's
two minutes) for quicker comparisons.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from limbscan.fileio import read_json_dict, write_json
from limbscan.logs import setup_console

ROOT = Path(__file__).resolve().parents[1]
REAL_LIMB = ROOT.parent / "shared" / "data" / "limbs" / "tt_scan_ampscan.stl"
PHANTOMS = ["tt-conical", "tt-cylindrical", "tf-aqua", "tf-ischial", f"mesh:{REAL_LIMB}"]
STAGES = ["frames", "masks", "markers", "sfm", "dense", "smooth", "measure"]
METRICS = ["mre_mm", "rmse_mm", "iqr_mm", "hausdorff_mm", "mae_deg", "volume_error_pct",
           "perimeter_error_max_pct"]


def _short(phantom: str) -> str:
    return "mesh-real-tt" if phantom.startswith("mesh:") else phantom


def _find(d: dict[str, Any], *names: str) -> Any:
    """First of ``names`` found in ``d`` or its nested 'metrics' mapping."""
    for source in (d, d.get("figures", {}) if isinstance(d.get("figures"), dict) else {}):
        for n in names:
            if n in source:
                v = source[n]
                return v.get("value", v) if isinstance(v, dict) else v
    return None


def run_one(phantom: str, preset: str, seed: int, out: Path, config: Path | None = None,
            duration: float | None = None) -> dict[str, Any]:
    from limbscan.errors import LimbscanError
    from limbscan.inputs import InputFolder
    from limbscan.pipeline import compare_with_truth, run_scan
    from limbscan.scanfolder import ScanFolder
    from limbscan.synth import synthesize

    name = f"{_short(phantom)}-{preset}{f'{duration:g}s' if duration else ''}-{seed}"
    scan = out / "cache" / name
    work = out / "work" / (name + (f"-{config.stem}" if config else ""))
    row: dict[str, Any] = {"phantom": _short(phantom), "preset": preset, "seed": seed}
    if duration:
        row["duration_s"] = duration
    if config:
        row["config"] = str(config)
    t0 = time.perf_counter()
    if not InputFolder(scan).has_ground_truth():
        try:
            synthesize(phantom, scan, preset=preset, seed=seed,
                       **({"duration_s": duration} if duration else {}))
        except LimbscanError as exc:
            return {**row, "status": f"synth failed ({exc.one_line()})"}
    row["render_s"] = round(time.perf_counter() - t0, 1)
    error = None
    try:
        result = run_scan(scan, work, preset, config)
    except LimbscanError as exc:
        error = exc
    timings = read_json_dict(ScanFolder(scan, work).timings_file) or {}
    for st in STAGES:
        row[f"{st}_s"] = timings.get("stages", {}).get(st, {}).get("seconds")
    row["total_s"] = timings.get("total_seconds")
    row["peak_mb"] = timings.get("peak_mb")
    if error is not None:
        return {**row, "status": f"run failed ({error.exit_code}: {error.one_line()})"}
    try:
        comp = compare_with_truth(result)
    except LimbscanError as exc:
        return {**row, "status": f"compare failed ({exc.one_line()})"}
    data = comp.to_json()
    write_json(work / "compare.json", data)
    row["compare"] = data
    row["mre_mm"] = _find(data, "mre_mm", "mre")
    row["rmse_mm"] = _find(data, "rmse_mm", "rmse")
    row["iqr_mm"] = _find(data, "iqr_mm", "iqr")
    row["hausdorff_mm"] = _find(data, "hausdorff_mm", "hausdorff")
    row["mae_deg"] = _find(data, "mae_deg", "mae")
    row["volume_error_pct"] = _find(data, "volume_error_pct", "verel_pct", "verel")
    row["perimeter_error_max_pct"] = _find(data, "perimeter_error_max_abs_pct")
    row["pass"] = data.get("passed")
    row["status"] = "ok"
    return row


def to_markdown(rows: list[dict[str, Any]]) -> str:
    cols = ["phantom", "preset", "status", *[f"{s}_s" for s in STAGES], "total_s", "peak_mb",
            *METRICS, "pass"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append(f"{v:.3g}" if isinstance(v, float) else ("" if v is None else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["ci"], help="presets to run (ci, video, ...)")
    ap.add_argument("--phantoms", nargs="+", default=PHANTOMS, help="phantoms (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="video path length of the rendered scans (default: the preset's)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench")
    ap.add_argument("--config", type=Path, default=None,
                    help="YAML config overrides laid over each preset (limbscan run --config)")
    args = ap.parse_args()
    setup_console()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in args.presets:
        for phantom in args.phantoms:
            print(f"== {phantom} / {preset}", file=sys.stderr)
            rows.append(run_one(phantom, preset, args.seed, args.out, args.config,
                                args.duration))
            (args.out / "results.json").write_text(json.dumps(rows, indent=2, default=str))
            (args.out / "results.md").write_text(to_markdown(rows))
    print(to_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
