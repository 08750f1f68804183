"""The acquisition section from a work folder, for the full report: stage A's scores of every
decoded frame, the selected frames (exposure and the blur of their markers' edges) and stage
C's poses of them. The figures, verdict and advice are the pre-run check's
(:func:`~limbscan.check.verdict.assess`), over the frames the run kept."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig
from limbscan.frames.video import scaled_size
from limbscan.markers.dictionary import get_dictionary
from limbscan.scanfolder import ScanFolder

from .capture import Capture, FrameSeries, MarkerFrame, View
from .detect import edge_stats, finish_blur
from .limits import CheckLimits
from .sample import frame_stats
from .verdict import assess


def _index(name: str) -> int | None:
    stem = name.rsplit(".", 1)[0]
    digits = stem.rsplit("_", 1)[-1]
    return int(digits) if digits.isdigit() else None


def work_section(scan: ScanFolder, config: PipelineConfig | None = None) -> dict[str, Any] | None:
    """The section (as :func:`limbscan.check.check_scan` returns it, ``origin`` "work
    folder") from ``scan``'s frames and markers stages; None before both have run.

    ``config``: the run's config (its limits; default: the config defaults)."""
    frames_rep = scan.load_report("frames")
    camera = scan.load_frames_camera()
    if not frames_rep or camera is None or not scan.has_marker_map():
        return None
    limits = CheckLimits.from_config(config) if config is not None else CheckLimits()
    poses = scan.load_marker_poses()
    observations = scan.load_marker_observations()
    rows = frames_rep.get("frames", [])
    if not rows:
        return None
    video = frames_rep.get("kind") == "video"
    fps = float(frames_rep.get("fps") or 30.0) if video else 0.0
    index = np.array([int(r["index"]) for r in rows])
    size = (camera.width, camera.height)
    score_size = scaled_size(size[0], size[1], limits.score_width)
    mean = np.full(len(rows), np.nan)
    clipped = np.full(len(rows), np.nan)
    pos = {int(i): k for k, i in enumerate(index.tolist())}
    marker_frames: list[MarkerFrame] = []
    views: list[View] = []
    cells = int(get_dictionary(scan.input.load_scan_info().markers.dictionary).markerSize) + 2
    upright = tuple(int(v) for v in frames_rep.get("upright_size", size))
    full_scale = upright[0] / size[0]
    for path in scan.frame_paths():
        i = _index(path.name)
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if i is None or i not in pos or gray is None:
            continue
        k = pos[i]
        _, mean[k], clipped[k] = frame_stats(gray, score_size)
        tags = observations.get(path.name, {})
        edges, cell = edge_stats(gray, list(tags.values()), cells) if tags else (None, None)
        sides = [float(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1).mean())
                 for q in tags.values()]
        t = float(rows[k]["time_s"]) if video else None
        name = rows[k].get("source", path.name) if not video else path.name
        marker_frames.append(MarkerFrame(i, t, name, tags, edges, None, cell,
                                         float(np.median(sides)) * full_scale
                                         if sides else None))
        v = View(i, t, name, len(tags), path.name in poses)
        if v.posed:
            c = poses[path.name].centre
            v.azimuth_deg = math.degrees(math.atan2(c[1], c[0])) % 360.0
            v.elevation_deg = math.degrees(math.atan2(c[2], math.hypot(c[0], c[1])))
            v.distance_mm = float(np.linalg.norm(c))
        views.append(v)
    finish_blur(marker_frames, full_scale)
    series = FrameSeries(index, index / fps if video else None,
                         np.array([float(r["sharpness"]) for r in rows]), mean, clipped,
                         [] if video else [str(r.get("source", "")) for r in rows])
    source = frames_rep.get("source")
    cap = Capture("video" if video else "stills",
                  str(source) if video else f"{len(rows)} photos", fps,
                  (upright[0], upright[1]), size, camera.fx, series, marker_frames, views,
                  len(scan.load_marker_map().tags), origin="work folder")
    return assess(cap, limits)
