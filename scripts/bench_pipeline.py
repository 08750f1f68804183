#!/usr/bin/env python3
"""End-to-end benchmark: synthetic scans of every phantom -> limbscan run -> limbscan compare.

Writes ``bench/results.json`` and ``bench/results.md``: per-stage time, total time,
peak memory, and the accuracy figures against the ground truth (MRE, RMSE, IQR,
Hausdorff, MAE, VErel, perimeter error) with pass/fail against the clinical
thresholds. Rendered scans are cached in ``bench/cache/`` (git-ignored).

    .venv/bin/python scripts/bench_pipeline.py --presets ci
    .venv/bin/python scripts/bench_pipeline.py --presets ci video --phantoms tt-conical
    .venv/bin/python scripts/bench_pipeline.py --presets ci --config overrides.yaml --out /tmp/b

``--config`` lays a YAML file of config overrides over each preset (``limbscan run
--config``), to measure a setting end to end before it goes into a preset.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import yaml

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


def run_one(phantom: str, preset: str, seed: int, out: Path, config: Path | None = None
            ) -> dict[str, Any]:
    from limbscan.cli import main as cli

    scan = out / "cache" / f"{_short(phantom)}-{preset}-{seed}"
    work = out / "work" / f"{_short(phantom)}-{preset}-{seed}"
    row: dict[str, Any] = {"phantom": _short(phantom), "preset": preset, "seed": seed}
    if config:
        row["config"] = str(config)
    t0 = time.perf_counter()
    if not (scan / "ground_truth" / "limb.ply").is_file():
        code = cli(["synth", "--phantom", phantom, "--preset", preset, "--seed", str(seed),
                    "--out", str(scan)])
        if code != 0:
            return {**row, "status": f"synth failed ({code})"}
    row["render_s"] = round(time.perf_counter() - t0, 1)
    code = cli(["run", str(scan), "--work", str(work), "--preset", preset,
                *(["--config", str(config)] if config else [])])
    timings = json.loads((work / "report" / "timings.json").read_text()) \
        if (work / "report" / "timings.json").is_file() else {}
    for st in STAGES:
        row[f"{st}_s"] = timings.get("stages", {}).get(st, {}).get("seconds")
    row["total_s"] = timings.get("total_seconds")
    row["peak_mb"] = timings.get("peak_mb")
    if code != 0:
        return {**row, "status": f"run failed ({code})"}
    cmp_json = work / "compare.json"
    roi = yaml.safe_load((scan / "scan.yaml").read_text()).get("roi") or {}
    flags = {"length_mm": "--roi-length", "height_mm": "--roi-height", "landmark_mm": "--landmark"}
    roi_args: list[str] = []
    for key, flag in flags.items():
        if roi.get(key) is not None:
            value = roi[key]
            roi_args = [flag, *([str(v) for v in value] if isinstance(value, list) else [str(value)])]
    cli(["compare", str(work / "result" / "limb.ply"), str(scan / "ground_truth" / "limb.ply"),
         "--no-align", *roi_args, "--json", str(cmp_json)])
    if not cmp_json.is_file():
        return {**row, "status": "compare failed"}
    data = json.loads(cmp_json.read_text())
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
    ap.add_argument("--out", type=Path, default=ROOT / "bench")
    ap.add_argument("--config", type=Path, default=None,
                    help="YAML config overrides laid over each preset (limbscan run --config)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in args.presets:
        for phantom in args.phantoms:
            print(f"== {phantom} / {preset}", file=sys.stderr)
            rows.append(run_one(phantom, preset, args.seed, args.out, args.config))
            (args.out / "results.json").write_text(json.dumps(rows, indent=2, default=str))
            (args.out / "results.md").write_text(to_markdown(rows))
    print(to_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
