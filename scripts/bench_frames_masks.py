#!/usr/bin/env python
"""Benchmark stages A (frames) and B (masks): speed at 1080p, and mask IoU on synthetic scans.

Speed: a 1080p video (``--video`` or a procedural test-scene video rendered here) runs
through stage A (frames/s = decoded frames / stage time, both decode passes included),
then stage B runs on the selected frames with each backend (masks/s).

IoU (``--iou SCAN ...``, folders made by ``limbscan synth``): masks of the frames that
have a ground-truth object mask (``ground_truth/masks/object/``), against it; blurred
frames (which stage A drops) are reported apart.

Writes ``bench/frames_masks.json`` and ``bench/frames_masks.md``.

    python scripts/bench_frames_masks.py                       # speed only
    python scripts/bench_frames_masks.py --iou /tmp/limbscan-cache/tt-conical-ci-0 --stride 2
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

from limbscan.config import MasksConfig, load_preset  # noqa: E402
from limbscan.inputs import inspect_folder  # noqa: E402
from limbscan.scanfolder import ScanFolder  # noqa: E402
from limbscan.segmentation import (  # noqa: E402
    OnnxSegmenter,
    aruco_detector,
    detect_markers,
    marker_prior,
    mask_iou,
    model_path,
    segment_frame,
)
from limbscan.stages.frames import extract_frames  # noqa: E402
from limbscan.stages.masks import segment  # noqa: E402
from limbscan.testscene import (  # noqa: E402
    Scene,
    SceneRenderer,
    camera_yaml_text,
    motion_blur,
    orbit,
    scan_yaml_text,
    write_video,
)
from limbscan.video import probe_video, stream_frames  # noqa: E402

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


def bench_iou(folder: Path, stride: int, backends: list[str]) -> dict[str, Any]:
    si = inspect_folder(folder)
    gt_dir = folder / "ground_truth" / "masks" / "object"
    cams = json.loads((folder / "ground_truth" / "cameras.json").read_text())
    blurred = {f["index"] for f in cams["frames"] if f.get("blurred", False)}
    idx = sorted(int(p.stem[6:]) for p in gt_dir.glob("frame_*.png"))[::stride]
    det = aruco_detector(si.info.markers.dictionary)
    model = OnnxSegmenter(model_path("u2netp")) if _have_model() else None
    priors = {}
    images = {}
    mc = MasksConfig()
    for i, img in stream_frames(probe_video(si.video), select=idx):
        corners, _ = detect_markers(det, img)
        images[i] = img
        priors[i] = marker_prior(corners, si.camera.K, si.camera.dist, si.info.markers.size_mm,
                                 mc.max_height_mm, mc.footprint_margin, mc.base_thickness_mm)
    res: dict[str, Any] = {"scan": folder.name, "frames": len(idx),
                           "blurred_frames": len([i for i in idx if i in blurred])}
    for name in backends:
        over = BACKENDS[name]
        if over["backend"] == "onnx" and model is None:
            continue
        cfg = dataclasses.replace(MasksConfig(), **over)
        per: dict[int, float] = {}
        t0 = time.perf_counter()
        for i in idx:
            m = segment_frame(images[i], cfg, priors[i], model if over["backend"] == "onnx" else None)
            gt = cv2.imread(str(gt_dir / f"frame_{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
            if gt is None:
                raise SystemExit(f"cannot read {gt_dir / f'frame_{i:06d}.png'}")
            per[i] = mask_iou(m.mask, gt)
        dt = time.perf_counter() - t0
        sharp = [v for i, v in per.items() if i not in blurred]
        allv = list(per.values())
        worst = min(per, key=lambda k: per[k])
        res[name] = {
            "sharp_mean": round(float(np.mean(sharp)), 4) if sharp else None,
            "sharp_min": round(float(np.min(sharp)), 4) if sharp else None,
            "all_mean": round(float(np.mean(allv)), 4), "all_min": round(float(np.min(allv)), 4),
            "worst_frame": worst, "worst_blurred": worst in blurred,
            "seconds_per_mask": round(dt / len(idx), 2),
            "per_frame": {str(k): round(v, 4) for k, v in per.items()},
        }
        print(f"{folder.name} {name}: sharp mean {res[name]['sharp_mean']} min "
              f"{res[name]['sharp_min']}; all mean {res[name]['all_mean']} min "
              f"{res[name]['all_min']}", flush=True)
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
        lines += ["## Mask IoU vs ground_truth/masks/object", "",
                  "| scan | backend | frames | sharp mean | sharp min | all mean | all min |",
                  "|---|---|---|---|---|---|---|"]
        for r in data["iou"]:
            for name in BACKENDS:
                if name in r:
                    v = r[name]
                    lines.append(f"| {r['scan']} | {name} | {r['frames']} "
                                 f"({r['blurred_frames']} blurred) | {v['sharp_mean']} | "
                                 f"{v['sharp_min']} | {v['all_mean']} | {v['all_min']} |")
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
    ap.add_argument("--stride", type=int, default=1, help="use every n-th ground-truth mask")
    ap.add_argument("--backends", nargs="*", default=list(BACKENDS), choices=list(BACKENDS))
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
    data["iou"] = [bench_iou(s, args.stride, args.backends) for s in args.iou]
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "frames_masks" if not args.no_speed else "frames_masks_iou"
    (args.out / f"{stem}.json").write_text(json.dumps(data, indent=2) + "\n")
    write_markdown(args.out / f"{stem}.md", data)
    print(f"wrote {args.out / (stem + '.json')} and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
