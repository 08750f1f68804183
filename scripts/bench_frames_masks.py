#!/usr/bin/env python
"""Benchmark stages A (frames) and B (masks): speed at 1080p, and mask IoU on synthetic scans.

Speed: a 1080p video (``--video`` or a procedural test-scene video rendered here) runs
through stage A (frames/s = decoded frames / stage time, both decode passes included),
then stage B runs on the selected frames with each backend (masks/s).

IoU (``--iou SCAN ...``, folders made by ``limbscan synth``): stages A, C and B run as
the pipeline runs them (``--preset``), with each backend and ``masks.prior``; the masks
of the frames stage A selects are compared with ``ground_truth/masks/object/``.

Writes ``bench/frames_masks.json`` and ``bench/frames_masks.md``.

    python scripts/bench_frames_masks.py                       # speed only
    python scripts/bench_frames_masks.py --no-speed --iou /tmp/limbscan-cache/tt-conical-ci-0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from limbscan.config import load_preset  # noqa: E402
from limbscan.frames.video import probe_video  # noqa: E402
from limbscan.inputs import inspect_folder  # noqa: E402
from limbscan.masks.onnx import model_path  # noqa: E402
from limbscan.masks.quality import mask_iou  # noqa: E402
from limbscan.runner import run_pipeline  # noqa: E402
from limbscan.scanfolder import ScanFolder  # noqa: E402
from limbscan.stages.frames import extract_frames  # noqa: E402
from limbscan.stages.masks import segment  # noqa: E402
from limbscan.synth.scenes.drawn import (  # noqa: E402
    Scene,
    SceneRenderer,
    camera_yaml_text,
    motion_blur,
    orbit,
    scan_yaml_text,
    write_video,
)

BACKENDS: dict[str, dict[str, Any]] = {
    "onnx+grabcut": {"backend": "onnx", "refine": "grabcut"},
    "onnx": {"backend": "onnx", "refine": "none"},
    "grabcut": {"backend": "grabcut", "refine": "none"},
}


def make_test_video(folder: Path, n_views: int, repeats: int) -> Path:
    scene = Scene(width=1920, height=1080, focal=1500.0)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "camera.yaml").write_text(camera_yaml_text(scene))
    (folder / "scan.yaml").write_text(scan_yaml_text(scene))
    r = SceneRenderer(scene)
    frames = []
    for k, (R, t) in enumerate(orbit(n_views, turns=0.5)):
        img = r.render(R, t)[0]
        for j in range(repeats):
            frames.append(motion_blur(img, 15, 40.0 * j) if (k + j) % 3 == 1 else img)
    write_video(folder / "video.mp4", frames, 30.0, (scene.width, scene.height))
    return folder


def bench_speed(folder: Path, n_masks: int) -> dict[str, Any]:
    si = inspect_folder(folder)
    info = probe_video(si.video)
    base = load_preset("video")
    cfg = dataclasses.replace(base, frames=dataclasses.replace(base.frames, min_frames=1,
                                                               target_frames=n_masks))
    out: dict[str, Any] = {"video": str(si.video), "size": [info.width, info.height]}
    with tempfile.TemporaryDirectory() as tmp:
        scan = ScanFolder(folder, Path(tmp) / "work")
        scan.create()
        with scan.building("frames"):
            t0 = time.perf_counter()
            summary = extract_frames(scan, cfg, si)
            dt = time.perf_counter() - t0
        out["frames"] = {"decoded": summary["decoded"], "kept": summary["frames"],
                         "seconds": round(dt, 2), "frames_per_s": round(summary["decoded"] / dt, 1)}
        print(f"stage A: {summary['decoded']} frames in {dt:.1f} s "
              f"({summary['decoded'] / dt:.1f} frames/s)", flush=True)
        out["masks"] = {}
        for name, over in BACKENDS.items():
            if over["backend"] == "onnx" and not _have_model():
                continue
            mcfg = dataclasses.replace(cfg, masks=dataclasses.replace(cfg.masks, **over))
            with scan.building("masks"):
                t0 = time.perf_counter()
                s = segment(scan, mcfg, si)
                dt = time.perf_counter() - t0
            out["masks"][name] = {"masks": s["masks"], "seconds": round(dt, 2),
                                  "masks_per_s": round(s["masks"] / dt, 3),
                                  "seconds_per_mask": round(dt / s["masks"], 2)}
            print(f"stage B {name}: {s['masks']} masks in {dt:.1f} s "
                  f"({dt / s['masks']:.2f} s/mask)", flush=True)
    return out


def _have_model() -> bool:
    try:
        model_path("u2netp")
    except Exception:
        return False
    return True


def bench_iou(folder: Path, preset: str, backends: list[str], priors: list[str],
              work: Path) -> dict[str, Any]:
    """Run stages A, C and B (the pipeline's order) on a synthetic scan with each backend
    and prior, and compare the selected frames' masks with the ground truth."""
    si = inspect_folder(folder)
    scan = ScanFolder(folder, work)
    gt_dir = scan.input.truth_masks_dir("object")
    base = load_preset(preset)
    res: dict[str, Any] = {"scan": folder.name, "preset": preset}
    for name in backends:
        over = BACKENDS[name]
        if over["backend"] == "onnx" and not _have_model():
            continue
        for prior in priors:
            cfg = dataclasses.replace(base, masks=dataclasses.replace(base.masks, prior=prior,
                                                                      **over))
            t0 = time.perf_counter()
            run_pipeline(scan, cfg, si, to_stage="masks")
            dt = time.perf_counter() - t0
            report = json.loads(scan.masks_report.read_text())
            per: dict[str, float] = {}
            for rec in report["per_frame"]:
                gt = cv2.imread(str(gt_dir / rec["frame"]), cv2.IMREAD_GRAYSCALE)
                if gt is None:
                    raise SystemExit(f"no ground-truth mask {gt_dir / rec['frame']}")
                m = cv2.imread(str(scan.mask_path(rec["frame"])), cv2.IMREAD_GRAYSCALE)
                per[rec["frame"]] = mask_iou(m, gt)
            worst = min(per, key=lambda k: per[k])
            key = f"{name}, {prior} prior"
            res.setdefault("frames", len(per))
            res[key] = {
                "mean": round(float(np.mean(list(per.values()))), 4),
                "min": round(per[worst], 4), "worst_frame": worst,
                "frames_with_map_prior": report.get("frames_with_map_prior", 0),
                "seconds": round(dt, 1),
                "per_frame": {k: round(v, 4) for k, v in per.items()},
            }
            print(f"{folder.name} {key}: mean {res[key]['mean']} min {res[key]['min']} "
                  f"({worst})", flush=True)
    return res


def write_markdown(path: Path, data: dict[str, Any]) -> None:
    lines = ["# Stages A/B benchmark", "", f"Machine: {data['machine']}", ""]
    sp = data.get("speed")
    if sp:
        f = sp["frames"]
        lines += [f"## Speed ({sp['size'][0]}x{sp['size'][1]}, {sp['video']})", "",
                  "| step | items | seconds | rate |", "|---|---|---|---|",
                  f"| stage A frames (decode+score, write {f['kept']}) | {f['decoded']} | "
                  f"{f['seconds']} | {f['frames_per_s']} frames/s |"]
        for name, m in sp["masks"].items():
            lines.append(f"| stage B masks, {name} | {m['masks']} | {m['seconds']} | "
                         f"{m['masks_per_s']} masks/s ({m['seconds_per_mask']} s/mask) |")
        lines.append("")
    if data.get("iou"):
        lines += ["## Mask IoU vs ground_truth/masks/object (the frames stage A selects)", "",
                  "| scan | preset | backend, prior | frames | mean | min (frame) |",
                  "|---|---|---|---|---|---|"]
        for r in data["iou"]:
            for key, v in r.items():
                if isinstance(v, dict):
                    lines.append(f"| {r['scan']} | {r['preset']} | {key} | {r['frames']} | "
                                 f"{v['mean']} | {v['min']} ({v['worst_frame']}) |")
        lines.append("")
    path.write_text("\n".join(lines))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--video-scan", type=Path, default=None,
                    help="scan folder with a 1080p video (default: render a test-scene video)")
    ap.add_argument("--views", type=int, default=30, help="test-scene views (each repeated)")
    ap.add_argument("--repeats", type=int, default=4, help="frames per test-scene view")
    ap.add_argument("--masks", type=int, default=6, help="frames kept for the masks timing")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed benchmark")
    ap.add_argument("--iou", type=Path, nargs="*", default=[], help="synthetic scan folders")
    ap.add_argument("--preset", default="ci", help="preset of the IoU runs")
    ap.add_argument("--backends", nargs="*", default=list(BACKENDS), choices=list(BACKENDS))
    ap.add_argument("--priors", nargs="*", default=["map"], choices=["map", "frame"],
                    help="masks.prior values to compare")
    ap.add_argument("--work", type=Path, default=None,
                    help="work folders of the IoU runs (default: a temporary folder)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    data: dict[str, Any] = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, "
                                       f"{platform.python_version()}, cv2 {cv2.__version__}",
                            "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if not args.no_speed:
        if args.video_scan is None:
            with tempfile.TemporaryDirectory() as tmp:
                folder = make_test_video(Path(tmp) / "scene1080", args.views, args.repeats)
                data["speed"] = bench_speed(folder, args.masks)
                data["speed"]["video"] = f"test scene, {args.views * args.repeats} frames"
        else:
            data["speed"] = bench_speed(args.video_scan, args.masks)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        data["iou"] = [bench_iou(s, args.preset, args.backends, args.priors, work / s.name)
                       for s in args.iou]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "frames_masks" if not args.no_speed else "frames_masks_iou"
    (args.out / f"{stem}.json").write_text(json.dumps(data, indent=2) + "\n")
    write_markdown(args.out / f"{stem}.md", data)
    print(f"wrote {args.out / (stem + '.json')} and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
