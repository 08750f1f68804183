#!/usr/bin/env python3
"""Benchmark of stage D `sfm`: time and accuracy, exhaustive vs pose-based matching.

For each synthetic scan it prepares the stage's inputs once, then runs the stage once
per scheme on identical inputs and compares the model with the ground truth. Schemes
(``--matchers``): ``exhaustive`` is the paper's path (every pair matched, COLMAP's
incremental mapper); ``poses`` the cheaper one (pairs chosen from the marker-map poses'
view overlap, the matches triangulated from those poses: ``sfm.mapper: marker-poses``);
``sequential`` sequential matching with the incremental mapper. Figures:
registered fraction, camera-centre error (median/max), scale error, distance of the
sparse limb points to ``ground_truth/limb.ply``. The inputs (``--inputs``):

* ``pipeline`` (default): stages A-C (frames, markers, masks) run as ``limbscan run``
  runs them, so the figures are the pipeline's;
* ``truth``: ``n`` frames evenly spread over the rendered ones (decoded from
  ``video.mp4`` with PyAV, or the stills), the ground-truth object masks, and the
  ground-truth cameras perturbed by ~0.3 mm / 0.05 deg as a stand-in for the marker map;
  there are no marker corners, so the stage keeps the feature-only model
  (``sfm.refine: features``).

Scans come from ``limbscan synth`` (cached in /tmp/limbscan-cache/<phantom>-<preset>-<seed>/;
rendered if absent) or, with ``--test-scene``, from the small ray-cast scene of
``limbscan.synth.scenes.raycast`` (when synth is unavailable).

    .venv/bin/python scripts/bench_sfm.py --phantoms tt-conical --preset ci
    .venv/bin/python scripts/bench_sfm.py --preset video --phantoms tt-conical --threads 2
    .venv/bin/python scripts/bench_sfm.py --test-scene --frames 60

Writes ``<out>/sfm.json`` and ``<out>/sfm.md`` (default out: bench/sfm).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REAL_LIMB = ROOT.parent / "shared" / "data" / "limbs" / "tt_scan_ampscan.stl"
PHANTOMS = ["tt-conical", "tt-cylindrical", "tf-aqua", "tf-ischial", f"mesh:{REAL_LIMB}"]
CACHE = Path("/tmp/limbscan-cache")
"""Where rendered scans are cached (``--cache``)."""
SCHEMES: dict[str, dict[str, Any]] = {
    "exhaustive": {"matcher": "exhaustive", "mapper": "incremental"},
    "poses": {"matcher": "poses", "mapper": "marker-poses"},
    "sequential": {"matcher": "sequential", "mapper": "incremental"},
}
"""Stage D settings of each scheme (laid over the preset, under ``--set``)."""
TARGETS = {"registered_fraction": 0.95, "centre_error_median_mm": 0.3, "centre_error_max_mm": 1.5,
           "scale_error_pct": 0.05, "limb_point_distance_median_mm": 0.2}

ACCURACY = ("centre_error_median_mm", "centre_error_max_mm", "scale_error_pct",
            "limb_point_distance_median_mm")
"""Figures the cheaper scheme must match (within 10 %) relative to exhaustive."""

log = logging.getLogger("bench_sfm")


def short(phantom: str) -> str:
    return "mesh-real-tt" if phantom.startswith("mesh:") else phantom


def synth_scan(phantom: str, preset: str, seed: int) -> Path:
    from limbscan.errors import LimbscanError
    from limbscan.inputs import InputFolder
    from limbscan.synth import synthesize

    out = CACHE / f"{short(phantom)}-{preset}-{seed}"
    if not InputFolder(out).has_ground_truth():
        CACHE.mkdir(parents=True, exist_ok=True)
        try:
            synthesize(phantom, out, preset=preset, seed=seed)
        except LimbscanError as exc:
            raise SystemExit(f"limbscan synth {phantom} {preset} failed: {exc.one_line()}") from exc
    return out


def decode_frames(scan_dir: Path, indices: list[int]) -> dict[int, np.ndarray]:
    """BGR images of the source frames ``indices`` (video frame numbers or still order)."""
    import av
    import cv2

    wanted = set(indices)
    videos = sorted(p for p in scan_dir.iterdir() if p.suffix.lower() in (".mp4", ".mov", ".mkv"))
    out: dict[int, np.ndarray] = {}
    if videos:
        with av.open(str(videos[0])) as container:
            for i, frame in enumerate(container.decode(video=0)):
                if i in wanted:
                    out[i] = frame.to_ndarray(format="bgr24")
                if i >= max(wanted):
                    break
        return out
    stills = sorted((scan_dir / "photos").glob("*.jpg")) or sorted(scan_dir.glob("*.jpg"))
    for i in indices:
        img = cv2.imread(str(stills[i]))
        if img is not None:
            out[i] = img
    return out


def prepare_from_synth(scan_dir: Path, n_frames: int, work: Path, seed: int) -> Path:
    """Write 01_frames/02_masks/03_markers of a work folder from a synth scan's ground truth
    (sharp frames only, as stage A keeps; the ground truth marks motion-blurred ones)."""
    import cv2

    from limbscan.inputs import InputFolder, inspect_folder
    from limbscan.scanfolder import ScanFolder, frame_name
    from limbscan.synth.scenes.raycast import perturb

    truth = InputFolder(scan_dir)
    entries = truth.load_truth_cameras()["frames"]
    mask_dir = truth.truth_masks_dir("object")
    # like stage A: one frame per slot, the nearest sharp one (with a ground-truth mask
    # where the scan has masks for a sample of frames only)
    usable = [i for i, e in enumerate(entries) if not e.get("blurred", False)
              and (mask_dir / frame_name(int(e["index"]))).is_file()]
    if len(usable) < n_frames:
        usable = [i for i, e in enumerate(entries) if not e.get("blurred", False)]
    if len(usable) < n_frames:
        usable = list(range(len(entries)))
    slots = np.linspace(0, len(entries) - 1, min(n_frames, len(usable)))
    arr = np.array(usable)
    pick = sorted({int(arr[np.argmin(np.abs(arr - s))]) for s in slots})
    chosen = [entries[i] for i in pick]
    images = decode_frames(scan_dir, [int(e["index"]) for e in chosen])
    scan = ScanFolder(scan_dir, work)
    scan.create()
    for d in (scan.frames_dir, scan.masks_dir, scan.marker_cameras.parent):
        d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    frames: dict[str, Any] = {}
    for e in chosen:
        idx = int(e["index"])
        if idx not in images:
            continue
        name = frame_name(idx)
        img = images[idx]
        cv2.imwrite(str(scan.frames_dir / name), img)
        gt_mask = mask_dir / name
        mask = (np.asarray(cv2.imread(str(gt_mask), cv2.IMREAD_GRAYSCALE)) if gt_mask.is_file()
                else np.full(img.shape[:2], 255, np.uint8))
        cv2.imwrite(str(scan.mask_path(name)), mask)
        R, t = perturb(np.asarray(e["R"], float), np.asarray(e["t"], float), rng)
        frames[name] = {"R": R.tolist(), "t": t.tolist(), "n_tags": 0, "rms_px": 0.0}
    cam = inspect_folder(scan_dir).camera
    h, w = next(iter(images.values())).shape[:2]
    (scan.frames_camera).write_text(json.dumps(cam.scaled(w, h).to_yaml_dict()))
    scan.marker_cameras.write_text(json.dumps({"frames": frames}))
    return truth.ground_truth_dir


def prepare_with_pipeline(scan_dir: Path, work: Path, preset: str) -> Path:
    """Run stages A-C (frames, markers, masks) on ``scan_dir`` into ``work`` as ``limbscan
    run`` does; return the scan's ground-truth folder."""
    from limbscan.errors import LimbscanError
    from limbscan.inputs import InputFolder
    from limbscan.pipeline import run_scan

    try:
        run_scan(scan_dir, work, preset=preset, to="masks")
    except LimbscanError as exc:
        raise SystemExit(f"limbscan run --to masks on {scan_dir} failed: {exc.one_line()}") from exc
    return InputFolder(scan_dir).ground_truth_dir


def prepare_test_scene(n_frames: int, root: Path, seed: int) -> Path:
    """The tests' ray-cast scene, ``n_frames`` on three rings; returns its truth folder."""
    from limbscan.synth.scenes.raycast import Scene, base_mesh, limb_mesh, ring_cameras, write_scan

    per_ring = max(4, n_frames // 3)
    cams = ring_cameras(per_ring, (15.0, 35.0, 60.0))
    truth = root / "truth"
    if not (truth / "cameras.json").is_file():
        write_scan(root, cams, Scene(limb_mesh(), base_mesh(), seed=seed), noise_seed=seed)
        truth.mkdir(exist_ok=True)
        shutil.move(str(root / "truth.json"), truth / "cameras.json")
        limb_mesh().export(truth / "limb.ply")
    return truth


def run_matcher(prepared: Path, matcher: str, preset: str, extra: dict[str, Any],
                truth: Path, threads: int) -> dict[str, Any]:
    import pycolmap

    from limbscan.config import RuntimeConfig, load_preset, overlay
    from limbscan.errors import LimbscanError
    from limbscan.inputs import inspect_folder
    from limbscan.memory import PeakMemory
    from limbscan.scanfolder import ScanFolder
    from limbscan.stages.sfm import reconstruct_sparse
    from limbscan.validation.sfm_truth import ground_truth_errors, load_truth_centres

    cfg = overlay(load_preset(preset), {"sfm": {**SCHEMES[matcher], **extra}}, "bench")
    import dataclasses
    cfg = dataclasses.replace(cfg, runtime=RuntimeConfig(threads=threads))
    work = prepared.parent / f"work-{matcher}"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(prepared, work, symlinks=True)
    inp = Path(json.loads((prepared / "input.json").read_text())["input"])
    scan = ScanFolder(inp, work)
    row: dict[str, Any] = {"matcher": matcher, "overrides": {**SCHEMES[matcher], **extra}}
    t0 = time.perf_counter()
    try:
        with PeakMemory() as mem, scan.building("sfm"):
            summary = reconstruct_sparse(scan, cfg, inspect_folder(inp))
    except LimbscanError as exc:
        row.update(status="failed", error=exc.one_line(), seconds=round(time.perf_counter() - t0, 1))
        return row
    row["seconds"] = round(time.perf_counter() - t0, 1)
    row["peak_mb"] = round(mem.peak_mb)
    rep = json.loads(scan.sfm_report.read_text())
    rec = pycolmap.Reconstruction(scan.sfm_model_dir)
    errors = ground_truth_errors(rec, load_truth_centres(truth / "cameras.json"),
                                 truth / "limb.ply")
    row.update(status="ok", frames=rep["frames"], registered=rep["registered"],
               registered_fraction=rep["registered_fraction"], strategy=rep["strategy"],
               pairs=rep["pairs"], points=rep["points"],
               reprojection_px=rep["mean_reprojection_error_px"],
               alignment_median_mm=summary["alignment_residual_median_mm"],
               timings_s=rep["timings_s"], **errors)
    row["meets_targets"] = all(
        row.get(k) is not None and (row[k] >= v if k == "registered_fraction" else row[k] <= v)
        for k, v in TARGETS.items())
    return row


def markdown(results: list[dict[str, Any]]) -> str:
    cols = ["scan", "matcher", "status", "seconds", "frames", "registered_fraction", "pairs",
            "points", "reprojection_px", "centre_error_median_mm", "centre_error_max_mm",
            "scale_error_pct", "limb_point_distance_median_mm", "meets_targets"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in results:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    by_scan: dict[str, dict[str, dict[str, Any]]] = {}
    for r in results:
        by_scan.setdefault(r["scan"], {})[r["matcher"]] = r
    lines.append("")
    for name, rows in by_scan.items():
        ex, po = rows.get("exhaustive"), rows.get("poses")
        if ex and po and ex.get("status") == po.get("status") == "ok":
            worse = {k: po[k] / ex[k] - 1 for k in ACCURACY if ex.get(k) and po.get(k) is not None}
            within = all(v <= 0.10 for v in worse.values())
            lines.append(f"- {name}: poses scheme {ex['seconds'] / po['seconds']:.1f}x faster "
                         f"than exhaustive (stage time), matching "
                         f"{ex['timings_s']['match_s'] / po['timings_s']['match_s']:.1f}x faster; "
                         "accuracy " + ", ".join(f"{k} {v:+.0%}" for k, v in worse.items())
                         + (" (within 10 %)" if within else " (NOT within 10 %)"))
    lines.append("")
    lines.append("Targets: " + ", ".join(f"{k} {'>=' if k == 'registered_fraction' else '<='} {v}"
                                         for k, v in TARGETS.items()))
    return "\n".join(lines) + "\n"


def main() -> int:
    global CACHE
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", nargs="+", default=PHANTOMS)
    ap.add_argument("--preset", default="ci", help="synth preset, and the pipeline preset used")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=0,
                    help="frames given to the stage (default: the preset's frames.target_frames)")
    ap.add_argument("--matchers", nargs="+", default=["exhaustive", "poses"], choices=list(SCHEMES),
                    help="schemes to compare (see above)")
    ap.add_argument("--test-scene", action="store_true",
                    help="use the tests' ray-cast scene instead of `limbscan synth` scans")
    ap.add_argument("--inputs", choices=["pipeline", "truth"], default="pipeline",
                    help="stages A-C as the pipeline runs them, or built from the ground truth")
    ap.add_argument("--cache", type=Path, default=CACHE, help="rendered scans (reused)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="sfm config overrides, e.g. sift_peak_threshold=0.003 (YAML values)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "sfm")
    args = ap.parse_args()
    import yaml

    extra = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    if args.inputs == "truth" or args.test_scene:
        extra.setdefault("refine", "features")  # no marker corners to adjust with
    CACHE = args.cache
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    from limbscan.config import load_preset
    from limbscan.fileio import write_json, write_text

    preset = args.preset if args.preset in ("video", "photo", "fullframe", "fast", "ci") else "ci"
    n_frames = args.frames or load_preset(preset).frames.target_frames
    args.out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    sources: list[tuple[str, Path | None]] = (
        [("test-scene", None)] if args.test_scene else [(short(p), None) for p in args.phantoms])
    for (name, _), phantom in zip(sources, args.phantoms if not args.test_scene else [""],
                                  strict=False):
        prep_root = args.out / "work" / f"{name}-{args.preset}-{n_frames}"
        prepared = prep_root / "prepared"
        if prepared.exists():
            shutil.rmtree(prepared)
        t0 = time.perf_counter()
        if args.test_scene:
            truth = prepare_test_scene(n_frames, prep_root / "scene", args.seed)
            src_work, inp = prep_root / "scene" / "work", prep_root / "scene" / "scan"
        else:
            scan_dir = synth_scan(phantom, args.preset, args.seed)
            src_work, inp = prep_root / f"from-{args.inputs}", scan_dir
            if args.inputs == "truth":
                if src_work.exists():
                    shutil.rmtree(src_work)
                truth = prepare_from_synth(scan_dir, n_frames, src_work, args.seed)
            else:  # the runner skips the stages already done
                truth = prepare_with_pipeline(scan_dir, src_work, preset)
        shutil.copytree(src_work, prepared, symlinks=True)
        (prepared / "input.json").write_text(json.dumps({"input": str(inp)}))
        log.info("%s: inputs ready in %.0f s", name, time.perf_counter() - t0)
        for matcher in args.matchers:
            row = {"scan": name, "preset": args.preset, **run_matcher(
                prepared, matcher, preset, extra, truth, args.threads)}
            log.info("%s %s: %s", name, matcher, {k: row.get(k) for k in (
                "status", "seconds", "registered_fraction", "centre_error_median_mm",
                "centre_error_max_mm", "scale_error_pct", "limb_point_distance_median_mm",
                "error")})
            results.append(row)
            write_json(args.out / "sfm.json", {"results": results, "targets": TARGETS})
            write_text(args.out / "sfm.md", markdown(results))
    print(markdown(results))
    return 0 if all(r.get("status") == "ok" for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
