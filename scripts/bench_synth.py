#!/usr/bin/env python
"""Benchmark ``limbscan synth``: seconds per frame at 1080p (and optionally other sizes).

Measures (1) the raw renderer (colour pass with 4x MSAA, object-id pass) and
(2) the whole per-frame cost inside ``synthesize`` (render, masks, blur, noise,
H.264 encoding), and writes JSON and markdown.

    nice -n 10 python scripts/bench_synth.py --frames 30 --out /tmp/limbscan-bench/synth
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from limbscan.synth import cameras as cm
from limbscan.synth import markers_base as mb
from limbscan.synth import synthesize
from limbscan.synth.phantoms import get_phantom
from limbscan.synth.render import Renderer, build_scene


def bench_renderer(phantom: str, width: int, height: int, frames: int) -> dict[str, float]:
    ph = get_phantom(phantom)
    t0 = time.perf_counter()
    scene = build_scene(ph, mb.layout(), seed=0, texels_per_mm=8.0)
    renderer = Renderer(scene, width, height, samples=4)
    setup = time.perf_counter() - t0
    K = cm.intrinsics(width, height, 27.9, None).K
    poses = cm.ring_path(np.random.default_rng(0), frames, 30, 500.0, 0.42 * ph.height_mm)
    renderer.render(K, poses[0].R, poses[0].t)  # warm-up (shader compilation)
    t0 = time.perf_counter()
    for p in poses:
        renderer.render(K, p.R, p.t)
    colour = (time.perf_counter() - t0) / frames
    t0 = time.perf_counter()
    for p in poses:
        renderer.render_ids(K, p.R, p.t)
    ids = (time.perf_counter() - t0) / frames
    renderer.release()
    return {"setup_s": setup, "colour_msaa4_s_per_frame": colour, "ids_s_per_frame": ids}


def bench_synthesize(phantom: str, preset: str, frames: int, width: int | None,
                     height: int | None) -> dict[str, float]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-synth-"))
    try:
        overrides: dict[str, object] = {"duration_s": frames / 30.0}
        if width and height:
            overrides.update(width=width, height=height)
        res = synthesize(phantom, tmp / "scan", preset=preset, seed=0, **overrides)
        return {"frames": res.n_frames, "total_s": res.seconds, "s_per_frame": res.seconds_per_frame}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--frames", type=int, default=30, help="frames per measurement")
    ap.add_argument("--sizes", default="1920x1080", help="comma-separated WxH list")
    ap.add_argument("--out", type=Path, default=Path("/tmp/limbscan-bench/synth"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(v) for v in size.split("x"))
        r = bench_renderer(args.phantom, w, h, args.frames)
        s = bench_synthesize(args.phantom, "video", args.frames, w, h)
        rows.append({"size": size, **r, **{f"synth_{k}": v for k, v in s.items()}})
    load = os.getloadavg()
    report = {"phantom": args.phantom, "frames": args.frames,
              "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "loadavg_1m_at_end": load[0], "results": rows}
    (args.out / "bench_synth.json").write_text(json.dumps(report, indent=2) + "\n")
    lines = ["| size | renderer colour 4xMSAA (s/frame) | id pass (s/frame) | full synth (s/frame) |",
             "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['size']} | {r['colour_msaa4_s_per_frame']:.3f} | {r['ids_s_per_frame']:.3f} "
                     f"| {r['synth_s_per_frame']:.3f} |")
    lines.append(f"\n{os.cpu_count()} CPUs, 1-min load average at the end {load[0]:.1f}; "
                 f"{args.frames} frames of {args.phantom}.")
    (args.out / "bench_synth.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
