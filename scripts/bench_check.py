#!/usr/bin/env python
"""Benchmark of ``limbscan check``: its wall time on a 2-minute 1080p render (``limbscan synth``
preset ``video``, 3600 frames; target at most 30 s) and its verdicts on the test captures
(ci renders, 960x540, 7 s: a good one, one that skips a 90 degree side, a defocused one).

The 1080p video is timed twice: as rendered (x264's default GOP, keyframes seconds apart:
the check decodes every frame) and re-encoded with a keyframe every second, as phones write
them (the check reads the keyframes only when they sample the path densely enough).

The renders are cached under ``--cache`` (default ``/tmp/limbscan-cache``) and reused: the
1080p one takes 25 minutes on an idle 2-core machine, hours on a shared one. ``--proxy``
times 2-minute 1080p stand-ins made from the ci render instead (upscaled; looped for the
full decode, each frame held 17 times for the keyframes, so the walk has a video's pace);
they say how long the decoding takes, not what the verdict on a real 2-minute capture is.
The load average before and after each timing is recorded (the machine is shared). Writes
``bench/check.json``.

    .venv/bin/python scripts/bench_check.py
    .venv/bin/python scripts/bench_check.py --proxy
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from limbscan.check import check_scan  # noqa: E402
from limbscan.fileio import write_json  # noqa: E402
from limbscan.inputs import InputFolder  # noqa: E402
from limbscan.pipeline import prepare  # noqa: E402
from limbscan.synth import synthesize  # noqa: E402
from limbscan.tools import find_tool  # noqa: E402

TARGET_S = 30.0
CAPTURES: dict[str, dict[str, float]] = {
    "good": {},
    "gap90": {"azimuth_gap_deg": 90.0},
    "lens2.5": {"lens_blur_px": 2.5},
}
"""The test captures (tests/test_check.py): tt-conical ci seed 0 with these synth options."""


def render(out: Path, preset: str, **overrides: float) -> Path:
    if not InputFolder(out).has_ground_truth():
        t = time.perf_counter()
        synthesize("tt-conical", out, preset=preset, seed=0, **overrides)
        print(f"rendered {out} in {time.perf_counter() - t:.0f} s", flush=True)
    return out


def reencode(src: Path, out: Path, vf: str | None, extra: list[str], camera: Any = None) -> Path:
    """A copy of scan folder ``src`` whose video is re-encoded (x264 veryfast, crf 18) with the
    filter ``vf`` and the options ``extra``; ``camera``: its camera.yaml (default: src's)."""
    if (out / "video.mp4").is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    src_in, dst = InputFolder(src), InputFolder(out)
    dst.save_camera(camera or src_in.load_camera())
    dst.save_scan_yaml(src_in.scan_yaml.read_text().replace("preset: ci", "preset: video"))
    argv = [str(find_tool("ffmpeg")), "-v", "error", "-nostdin", "-y", "-i",
            str(src / "video.mp4"), *(["-vf", vf] if vf else []), "-c:v", "libx264",
            "-preset", "veryfast", "-crf", "18", *extra, str(out / ".video.mp4")]
    subprocess.run(argv, check=True)
    (out / ".video.mp4").rename(out / "video.mp4")
    return out


def timed_check(folder: Path) -> dict[str, Any]:
    scan_input, config, preset = prepare(folder)
    load0 = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    section = check_scan(scan_input, config)
    wall = time.perf_counter() - t
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {
        "scan": str(folder), "preset": preset, "frames": section["source"]["frames"],
        "size": section["source"]["size"], "duration_s": section["source"]["duration_s"],
        "wall_s": round(wall, 2),
        "cpu_s_python": round(cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime, 2),
        "cpu_s_ffmpeg": round(kids1.ru_utime + kids1.ru_stime - kids0.ru_utime - kids0.ru_stime, 2),
        "load_avg_before": round(load0, 2), "load_avg_after": round(os.getloadavg()[0], 2),
        "decoded": section["source"]["decoded"],
        "verdict": section["verdict"], "reasons": section["reasons"], "advice": section["advice"],
        "max_azimuth_gap_deg": section["coverage"]["max_gap_deg"],
        "gap_deg": section["coverage"]["gap_deg"],
        "posed_fraction": section["markers"]["posed_fraction"],
        "blurred_fraction": section["blur"]["blurred_fraction"],
        "median_edge_blur_px": section["blur"]["median_edge_blur_px"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/limbscan-cache"))
    ap.add_argument("--proxy", action="store_true",
                    help="time 1080p stand-ins made from the ci render, not the video render")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "check.json")
    args = ap.parse_args()
    captures = {name: render(args.cache / (f"check-tt-conical-ci-0-{name}" if kw
                                           else "tt-conical-ci-0"), "ci", **kw)
                for name, kw in CAPTURES.items()}
    if args.proxy:
        ci = captures["good"]
        cam = InputFolder(ci).load_camera().scaled(1920, 1080)
        videos = {
            "proxy: ci render looped 17x, upscaled to 1080p, x264 default GOP":
                reencode(ci, args.cache / "check-proxy-1080-looped", "loop=16:210:0,"
                         "scale=1920:1080:flags=bicubic", [], cam),
            "proxy: ci render, each frame held 17x (a 2-min walk), 1080p, keyframe every 1 s":
                reencode(ci, args.cache / "check-proxy-1080-held-g30",
                         "setpts=17*PTS,fps=30,scale=1920:1080:flags=bicubic", ["-g", "30"], cam),
        }
    else:
        video = render(args.cache / "tt-conical-video-0", "video")
        videos = {
            "synth video preset, as rendered (x264 default GOP)": video,
            "synth video preset, re-encoded with a keyframe every 1 s (as phones write)":
                reencode(video, args.cache / "check-tt-conical-video-0-g30", None, ["-g", "30"]),
        }
    timings = []
    for label, folder in videos.items():
        row = {"video": label, **timed_check(folder), "target_s": TARGET_S}
        row["within_target"] = row["wall_s"] <= TARGET_S
        timings.append(row)
        print(f"{label}: {row['wall_s']} s (target {TARGET_S:g}, {row['decoded']}), "
              f"{row['verdict']}", flush=True)
    rows = []
    for name, folder in captures.items():
        row = {"capture": name, "synth_options": CAPTURES[name], **timed_check(folder)}
        rows.append(row)
        print(f"{name}: {row['verdict']} in {row['wall_s']} s; {row['reasons']}", flush=True)
    write_json(args.out, {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
        "video_1080p": timings,
        "captures": rows,
        "command": "python scripts/bench_check.py" + (" --proxy" if args.proxy else ""),
    })
    print(json.dumps({"wall_s": [t["wall_s"] for t in timings],
                      "verdicts": {r["capture"]: r["verdict"] for r in rows}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
