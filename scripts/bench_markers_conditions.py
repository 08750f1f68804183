"""Stage C under real-like conditions, on `limbscan synth` photo scans (several seeds each).

Real photos of the printed base bring what the `ci` renders do not: small markers (60-100 px),
long focus or close range, strong radial distortion, defocus, sensor noise and JPEG, uneven
light, few views, other dictionaries. For each condition and seed a stills scan of one
phantom is rendered (``--preset photo`` at a reduced size, cached in ``--cache``), stage A
and stage C run with the ``photo`` preset (as ``limbscan run`` would) and the map is
compared with the ground truth (the metrics of ``scripts/bench_markers.py``). Requirement:
every map within +-0.1 % of the true scale and planar within 0.1 mm RMS, or a clear error;
the table shows each condition's worst seed. These renders are a tuning set: the real
photographs the issue measured stay outside the repository.

Writes ``bench_markers_conditions.json`` and ``.md`` to ``--out``.

    python scripts/bench_markers_conditions.py --out bench
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from bench_markers import TARGETS, bench_one, markdown_table, markers_options

from limbscan.errors import LimbscanError
from limbscan.fileio import write_json, write_text
from limbscan.inputs import InputFolder
from limbscan.logs import setup_console
from limbscan.synth import synthesize

CONDITIONS: dict[str, dict[str, Any]] = {
    "phone stills (20 mm tags, ~60 px)": {},
    "other dictionary: DICT_6X6_250, 30 mm": {"marker_dictionary": "DICT_6X6_250", "marker_size_mm": 30.0},
    "long focus, far (70 mm equiv., 800 mm)": {"focal_equiv_mm": 70.0, "distance_mm": 800.0},
    "close range, base fills the frame (300 mm)": {"distance_mm": 300.0},
    "radial distortion k1 -0.25": {"distortion": (-0.25, 0.06)},
    "radial distortion k1 -0.45": {"distortion": (-0.45, 0.2)},
    "defocus (lens blur 1.5 px)": {"lens_blur_px": 1.5},
    "sensor noise (x4), JPEG 70": {"noise_sigma": 6.0, "shot_noise": 0.3, "jpeg_quality": 70},
    "uneven light (60 % fall-off), sharpened": {"shading": 0.6, "sharpen": 1.0},
    "12 views": {"shots": 12},
    "all: long focus, k1 -0.4, defocus, noise, JPEG 80, 16 views": {
        "focal_equiv_mm": 60.0, "distance_mm": 700.0, "distortion": (-0.4, 0.15), "lens_blur_px": 1.0,
        "noise_sigma": 4.0, "shot_noise": 0.15, "jpeg_quality": 80, "shading": 0.4, "shots": 16},
}
"""The synth options (``limbscan.synth.synthesize`` overrides) of each condition: the real-like
set of the real-camera issue (small markers, long focus, close range, strong radial
distortion, defocus, noise, JPEG, uneven light, 12-25 views)."""

FRAMES_OPTIONS: dict[str, dict[str, Any]] = {"12 views": {"min_frames": 8}}
"""Stage A settings of a condition (the photo preset asks for 15 photos at least)."""

KEYS = ["frames_used", "tags_mapped", "scale_error_percent", "planarity_rms_mm", "corner_rms_rigid_mm",
        "observations_dropped", "frame_rms_max_px", "camera_centre_median_mm", "stage_seconds"]
REQUIREMENTS = {"scale_error_percent": 0.1, "planarity_rms_mm": 0.1}
"""Every map within +-0.1 % of the true scale and planar within 0.1 mm RMS, or a clear error."""


def run_condition(name: str, extra: dict[str, Any], seed: int, args: argparse.Namespace,
                  options: dict[str, Any]) -> dict[str, Any]:
    width, height = (int(v) for v in args.size.lower().split("x"))
    k = list(CONDITIONS).index(name)
    folder = args.cache / f"{args.phantom}-photo-{args.size}-{args.shots}-s{seed}-c{k}"
    if not InputFolder(folder).truth_markers.is_file():
        setup_console()  # the render's progress, as `limbscan synth` shows it
        synth = {"shots": args.shots, **extra}
        synthesize(args.phantom, folder, preset="photo", seed=seed, overwrite=True,
                   width=width, height=height, **synth)
    try:
        r = bench_one(folder, 0, preset="photo", markers_options=options,
                      frames_options=FRAMES_OPTIONS.get(name))
    except LimbscanError as exc:  # a clear error is an accepted outcome
        return {"synth_options": extra, "seed": seed, "error": exc.one_line()}
    r["observations_dropped"] = r.get("observations_dropped", 0)
    r["passes"] = all(abs(r[key]) <= limit for key, limit in REQUIREMENTS.items())
    return {"synth_options": extra, "seed": seed, **r}


def summary_row(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The worst seed of a condition (largest |scale error|), its pass count and errors."""
    ok = [r for r in runs if "error" not in r]
    row: dict[str, Any] = {"seeds": len(runs), "errors": len(runs) - len(ok),
                           "pass": sum(bool(r["passes"]) for r in ok)}
    if ok:
        worst = max(ok, key=lambda r: abs(r["scale_error_percent"]))
        row.update({key: worst[key] for key in KEYS})
        row["planarity_rms_mm"] = max(r["planarity_rms_mm"] for r in ok)
        row["observations_dropped"] = sum(int(r["observations_dropped"]) for r in ok)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--size", default="2000x1500", help="still size (the photo preset: 4000x3000)")
    ap.add_argument("--shots", type=int, default=20, help="stills per scan (a condition may set its own)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--conditions", nargs="+", default=None, help="names from the list (default: all)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/limbscan-cache/conditions"))
    ap.add_argument("--markers-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a markers: config value over the photo preset's, e.g. common_level=true")
    ap.add_argument("--out", type=Path, default=Path("/tmp/limbscan-bench/markers-conditions"))
    args = ap.parse_args()
    options = markers_options(args.markers_option)
    results: dict[str, list[dict[str, Any]]] = {}
    for name, extra in CONDITIONS.items():
        if args.conditions and name not in args.conditions:
            continue
        results[name] = []
        for seed in args.seeds:
            r = run_condition(name, extra, seed, args, options)
            results[name].append(r)
            print(name, seed, r.get("error") or {key: r[key] for key in KEYS}, flush=True)
    rows = {name: summary_row(runs) for name, runs in results.items()}
    write_json(args.out / "bench_markers_conditions.json",
               {"phantom": args.phantom, "size": args.size, "shots": args.shots, "seeds": args.seeds,
                "markers_options": options, "requirements": REQUIREMENTS, "targets_ci": TARGETS,
                "summary": rows, "results": results})
    table = markdown_table("condition (worst of the seeds)", rows, ["seeds", "pass", "errors", *KEYS])
    write_text(args.out / "bench_markers_conditions.md", table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
