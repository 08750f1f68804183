"""Accuracy and speed of stage C (`markers`) on `limbscan synth` scans.

For every phantom: render the scan with ``limbscan synth`` unless it is cached in
``/tmp/limbscan-cache/<phantom>-<preset>-<seed>/``, decode the video frames at the
ground-truth indices (every ``--every``-th one, blurred ones included) with PyAV, or
run the real `frames` stage (``--every 0``: the sharp frames the pipeline keeps), run
the real `markers` stage on them and compare with ``ground_truth/markers.json`` and ``cameras.json``:

* marker corner RMS (mm) after a rigid (no scale) alignment, and directly in the
  marker frame (checks the frame definition too);
* scale error: mean tag side vs the truth;
* camera centre error (median, mm) and rotation error (median, degrees), in the
  marker frame;
* reprojection RMS (px), planarity, run time.

With ``--every 0`` stage A also writes the preset's extra marker frames
(``frames.marker_frames``); the table counts the ones stage C used.

Writes ``bench_markers.json`` and ``bench_markers.md`` to ``--out``.

    python scripts/bench_markers.py --phantoms tt-conical tt-cylindrical tf-aqua tf-ischial
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from limbscan import srgb
from limbscan.config import PipelineConfig, load_preset
from limbscan.errors import LimbscanError
from limbscan.fileio import read_json, write_json, write_text
from limbscan.inputs import InputFolder, ScanInput, inspect_folder
from limbscan.logs import setup_console
from limbscan.runner import STAGES, Stage, run_pipeline
from limbscan.scanfolder import ScanFolder
from limbscan.synth import synthesize

# the targets for stage C on the ci scans
TARGETS = {"corner_rms_rigid_mm": 0.05, "camera_centre_median_mm": 0.5, "scale_error_percent": 0.05,
           "rotation_median_deg": 0.1}


def decoded_frames(video: Path, indices: set[int]) -> dict[int, np.ndarray]:
    out = {}
    with av.open(str(video)) as c:
        for k, frame in enumerate(c.decode(c.streams.video[0])):
            if k in indices:
                out[k] = frame.to_ndarray(format="bgr24")
            if k > max(indices):
                break
    return out


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def linear_light_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """What a real camera does and the renderer does not: blur in linear light, then the
    sRGB tone curve."""
    return srgb.to_srgb8(cv2.GaussianBlur(srgb.to_linear(img), (0, 0), sigma))


def markers_options(pairs: list[str]) -> dict[str, Any]:
    """``--markers-option KEY=VALUE`` arguments as config values (YAML-typed)."""
    return {key: yaml.safe_load(value) for key, value in (p.split("=", 1) for p in pairs)}


def markdown_table(first: str, results: dict[str, dict[str, Any]], keys: list[str]) -> str:
    """One row per result (its name in column ``first``), the ``keys`` as columns."""
    lines = [f"| {first} | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for name, r in results.items():
        cells = (f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "-")) for k in keys)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bench_one(folder: Path, every: int, correct_dilation: bool = True, tone: str = "linear",
              linear_blur: float = 0.0, preset: str = "ci",
              dilation_edge: str | None = None, markers_options: dict[str, Any] | None = None,
              frames_options: dict[str, Any] | None = None) -> dict[str, Any]:
    truth_m = InputFolder(folder).load_truth_markers()
    truth_c = InputFolder(folder).load_truth_cameras()
    gt_frames = {f["index"]: f for f in truth_c["frames"]}
    scan_input: ScanInput = inspect_folder(folder)
    images: dict[int, np.ndarray] = {}
    if every > 0:
        wanted = {i for i in gt_frames if i % every == 0}
        images = decoded_frames(next(folder.glob("video.*")), wanted)
        if linear_blur > 0:
            images = {i: linear_light_blur(img, linear_blur) for i, img in images.items()}

    def frames_stage(scan: ScanFolder, config: PipelineConfig, si: ScanInput) -> dict[str, Any]:
        scan.frames_dir.mkdir(parents=True)
        for i, img in images.items():
            cv2.imwrite(str(scan.frame_path(i)), img)
        write_json(scan.frames_camera, si.camera.to_yaml_dict())
        return {"frames": len(images)}

    work = Path(tempfile.mkdtemp(prefix="bench_markers_"))
    try:
        scan = ScanFolder(folder, work / "work")
        # the preset's stage C settings (e.g. markers.dilation_edge), as the pipeline runs
        markers_cfg = dataclasses.replace(
            load_preset(preset).markers, correct_dilation=correct_dilation, image_tone=tone,
            **({"dilation_edge": dilation_edge} if dilation_edge else {}), **(markers_options or {}))
        if every > 0:
            frames = Stage("frames", frames_stage, ("frames",))
            config = PipelineConfig(markers=markers_cfg)
        else:  # the frames stage A selects, with the preset's settings
            frames = next(s for s in STAGES if s.name == "frames")
            base = load_preset(preset)
            config = dataclasses.replace(base, markers=markers_cfg,
                                         frames=dataclasses.replace(base.frames, **(frames_options or {})))
        stages = (frames, Stage("markers", "limbscan.stages.markers:map_markers", ("markers",)))
        t0 = time.perf_counter()
        outcomes = run_pipeline(scan, config, scan_input, stages=stages)
        seconds = next(o.seconds for o in outcomes if o.name == "markers")
        elapsed = time.perf_counter() - t0
        n_frames = len(scan.frame_paths())
        mp = read_json(scan.marker_map)
        cams = read_json(scan.marker_cameras)["frames"]
        report = read_json(scan.markers_report)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ids = sorted(set(mp["markers"]) & set(truth_m["markers"]), key=int)
    est = np.concatenate([np.array(mp["markers"][i]["corners_mm"]) for i in ids])
    ref = np.concatenate([np.array(truth_m["markers"][i]) for i in ids])
    R, t = kabsch(est, ref)
    rigid_rms = float(np.sqrt(np.mean(np.sum((est @ R.T + t - ref) ** 2, axis=1))))
    direct_rms = float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
    per_tag = np.sqrt(np.mean(np.sum((est @ R.T + t - ref) ** 2, axis=1).reshape(-1, 4), axis=1))
    # scale: the best similarity fit (Umeyama) between the mapped and the true corners
    ec, rc = est - est.mean(0), ref - ref.mean(0)
    scale_err = float(np.sum((ec @ R.T) * rc) / np.sum(ec * ec) - 1)
    # and the map's extent: mean distance between tag centres vs the truth
    ce, cr = est.reshape(-1, 4, 3).mean(1), ref.reshape(-1, 4, 3).mean(1)
    iu = np.triu_indices(len(ce), 1)
    dist_e = np.linalg.norm(ce[:, None] - ce[None], axis=2)[iu]
    dist_r = np.linalg.norm(cr[:, None] - cr[None], axis=2)[iu]
    extent_err = float(dist_e.mean() / dist_r.mean() - 1)
    centre, rot = [], []
    for name, c in cams.items():
        g = gt_frames[int(name[6:12])]
        Rg, tg = np.array(g["R"]), np.array(g["t"])
        Re, te = np.array(c["R"]), np.array(c["t"])
        centre.append(float(np.linalg.norm(-Re.T @ te + Rg.T @ tg)))
        rot.append(float(np.rad2deg(Rotation.from_matrix(Re @ Rg.T).magnitude())))
    return {
        "frames": n_frames, "frames_used": len(cams),
        "marker_frames_used": report.get("marker_frames", {}).get("used", 0), "tags_mapped": len(ids),
        "tags_truth": len(truth_m["markers"]),
        "corner_rms_rigid_mm": rigid_rms, "corner_rms_direct_mm": direct_rms,
        "tag_error_rigid_mm": {i: round(float(e), 4) for i, e in zip(ids, per_tag, strict=True)},
        "scale_error_percent": 100 * scale_err,
        "centre_distance_error_percent": 100 * extent_err,
        "frames_rejected": report["frames_rejected"],
        "observations_dropped": len(report.get("observations_dropped", [])),
        "camera_centre_median_mm": float(np.median(centre)), "camera_centre_max_mm": float(np.max(centre)),
        "rotation_median_deg": float(np.median(rot)), "rotation_max_deg": float(np.max(rot)),
        "reprojection_rms_px": report["overall_rms_px"], "frame_rms_max_px": report["frame_rms_px"]["max"],
        "planarity_rms_mm": report["planarity_rms_mm"],
        "free_side_spread_percent": report["scale_consistency"]["relative_spread_percent"],
        "stage_seconds": seconds, "total_seconds": elapsed,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantoms", nargs="+",
                    default=["tt-conical", "tt-cylindrical", "tf-aqua", "tf-ischial"])
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=5,
                    help="use every N-th ground-truth frame (0: the frames stage A selects, "
                         "as the pipeline runs)")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/limbscan-cache"))
    ap.add_argument("--no-correct-dilation", dest="correct_dilation", action="store_false",
                    help="markers.correct_dilation: false")
    ap.add_argument("--tone", choices=["linear", "srgb"], default="linear",
                    help="markers.image_tone")
    ap.add_argument("--dilation-edge", choices=["level", "centroid"], default=None,
                    help="markers.dilation_edge (default: the preset's)")
    ap.add_argument("--linear-blur", type=float, default=0.0, metavar="SIGMA",
                    help="degrade the frames: Gaussian blur of SIGMA px in linear light, "
                         "then the sRGB tone curve (as a real camera)")
    ap.add_argument("--markers-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a markers: config value over the preset's, e.g. dilation_per_tag=true")
    ap.add_argument("--out", type=Path, default=Path("/tmp/limbscan-bench/markers"))
    args = ap.parse_args()
    options = markers_options(args.markers_option)
    results: dict[str, Any] = {}
    for ph in args.phantoms:
        folder = args.cache / f"{ph}-{args.preset}-{args.seed}"
        if not InputFolder(folder).truth_markers.is_file():
            setup_console()  # the render's progress, as `limbscan synth` shows it
            try:
                synthesize(ph, folder, preset=args.preset, seed=args.seed)
            except LimbscanError as exc:
                print(f"synth {ph} failed: {exc.one_line()}", file=sys.stderr)
                continue
        results[ph] = bench_one(folder, args.every, args.correct_dilation, args.tone,
                                args.linear_blur, args.preset, args.dilation_edge, options)
        print(ph, json.dumps(results[ph], indent=1))
    write_json(args.out / "bench_markers.json", {"preset": args.preset, "seed": args.seed,
                                                 "correct_dilation": args.correct_dilation,
                                                 "image_tone": args.tone,
                                                 "dilation_edge": args.dilation_edge or "preset",
                                                 "linear_blur_px": args.linear_blur,
                                                 "markers_options": options,
                                                 "every": args.every, "targets": TARGETS, "results": results})
    keys = ["frames_used", "marker_frames_used", "tags_mapped", "corner_rms_rigid_mm", "corner_rms_direct_mm",
            "scale_error_percent", "centre_distance_error_percent", "camera_centre_median_mm",
            "rotation_median_deg", "frame_rms_max_px", "stage_seconds"]
    table = markdown_table("phantom", results, keys)
    write_text(args.out / "bench_markers.md", table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
