"""Stage C under the conditions of real photographs, on `limbscan synth` photo scans.

Real photos of the printed base bring what the `ci` renders do not: other dictionaries and
marker sizes (set in ``scan.yaml``), defocus, a phone's sharpening and uneven light. For
each condition a stills scan of one phantom is rendered (``--preset photo`` at a reduced
size, cached in ``--cache``), stage A and stage C run with the scan's own preset (as
``limbscan run`` would) and the map is compared with the ground truth (the metrics of
``scripts/bench_markers.py``). The issue's requirements for real photos: the map stays
planar where the tags are (planarity RMS), every image's reprojection RMS stays under 1 px;
and the ``ci`` accuracy targets are listed alongside.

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
    "photo (DICT_4X4_50, 20 mm)": {},
    "DICT_6X6_250, 30 mm": {"marker_dictionary": "DICT_6X6_250", "marker_size_mm": 30.0},
    "DICT_5X5_100, 15 mm": {"marker_dictionary": "DICT_5X5_100", "marker_size_mm": 15.0},
    "lens blur 1 px": {"lens_blur_px": 1.0},
    "lens blur 2 px": {"lens_blur_px": 2.0},
    "sharpened (unsharp mask 1.0)": {"sharpen": 1.0},
    "uneven light (60 % fall-off)": {"shading": 0.6},
    "all: 6x6 30 mm, blur 1 px, sharpened, uneven light": {
        "marker_dictionary": "DICT_6X6_250", "marker_size_mm": 30.0, "lens_blur_px": 1.0,
        "sharpen": 1.0, "shading": 0.5},
}
"""The synth options (``limbscan.synth.synthesize`` overrides) of each condition."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--size", default="2000x1500", help="still size (the photo preset: 4000x3000)")
    ap.add_argument("--shots", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--conditions", nargs="+", default=None, help="names from the list (default: all)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/limbscan-cache/conditions"))
    ap.add_argument("--markers-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a markers: config value over the photo preset's, e.g. common_level=true")
    ap.add_argument("--out", type=Path, default=Path("/tmp/limbscan-bench/markers-conditions"))
    args = ap.parse_args()
    options = markers_options(args.markers_option)
    width, height = (int(v) for v in args.size.lower().split("x"))
    results: dict[str, Any] = {}
    for k, (name, extra) in enumerate(CONDITIONS.items()):
        if args.conditions and name not in args.conditions:
            continue
        folder = args.cache / f"{args.phantom}-photo-{args.size}-{args.shots}-{args.seed}-c{k}"
        if not InputFolder(folder).truth_markers.is_file():
            setup_console()  # the render's progress, as `limbscan synth` shows it
            try:
                synthesize(args.phantom, folder, preset="photo", seed=args.seed, overwrite=True,
                           width=width, height=height, shots=args.shots, **extra)
            except LimbscanError as exc:
                print(f"synth {name} failed: {exc.one_line()}", file=sys.stderr)
                continue
        r = bench_one(folder, 0, preset="photo", markers_options=options)
        results[name] = {"synth_options": extra, **r}
        print(name, {key: r[key] for key in ("corner_rms_rigid_mm", "scale_error_percent", "frame_rms_max_px",
                                              "planarity_rms_mm")}, flush=True)
    write_json(args.out / "bench_markers_conditions.json",
               {"phantom": args.phantom, "size": args.size, "shots": args.shots, "seed": args.seed,
                "markers_options": options,
                "requirements": {"frame_rms_max_px": 1.0},
                "targets_ci": TARGETS,
                "results": results})
    keys = ["frames_used", "tags_mapped", "corner_rms_rigid_mm", "scale_error_percent", "planarity_rms_mm",
            "frame_rms_max_px", "camera_centre_median_mm", "rotation_median_deg", "stage_seconds"]
    table = markdown_table("condition", results, keys)
    write_text(args.out / "bench_markers_conditions.md", table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
