"""Stage A `frames`: sharp, well-spread, upright frames from a video or a set of stills.

Reads the scan's video or photos; writes the frames (``scan.frame_path``), the grey
frames for the marker map (``scan.marker_frame_path``), ``scan.frames_camera``,
``scan.frames_report`` and ``scan.frames_plot``. The scoring and selection are
:mod:`limbscan.frames`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig
from limbscan.errors import InputError, StageError
from limbscan.frames.camera import frames_camera, output_camera, output_size
from limbscan.frames.plot import plot_sharpness
from limbscan.frames.select import marker_frame_indices, score_video, select_frames, video_report
from limbscan.frames.stills import score_stills, select_stills, still_frame, stills_report
from limbscan.frames.video import probe_video, scaled_size, stream_frames
from limbscan.inputs import ScanInput
from limbscan.logs import progress
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)


def extract_frames(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    """Stage A: write the selected frames, their intrinsics, a report and a plot."""
    scan.frames_dir.mkdir(parents=True, exist_ok=True)
    if scan_input.kind == "video":
        videos = [p for p in scan_input.media if p.suffix.lower() not in (".jpg", ".jpeg", ".png")]
        if len(videos) != 1 or len(scan_input.media) != 1:
            raise InputError(f"{scan_input.folder} holds {len(scan_input.media)} media files; "
                             "stage frames reads one video or a set of photos",
                             "keep one video (or only photos) in the scan folder")
        return _extract_video(scan, config, scan_input, videos[0])
    return _extract_stills(scan, config, scan_input)


def _extract_video(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput,
                   video: Path) -> dict[str, Any]:
    cfg = config.frames
    info = probe_video(video)
    camera = frames_camera(scan_input.camera, video, info.width, info.height,
                           scan_input.camera_yaml)
    log_path = scan.tool_log("frames", "ffmpeg")
    score_size = scaled_size(info.width, info.height, cfg.score_width)
    threads = config.runtime.n_threads()
    s = score_video(info, score_size, log_path, threads)
    fps = info.fps if info.fps > 0 else 30.0
    kept, thr, reasons = select_frames(s, fps, cfg)
    n_sharp = int(np.sum(s >= thr - 1e-9))
    if len(kept) < cfg.min_frames:
        raise StageError("frames", f"only {len(kept)} sharp frames could be selected from "
                         f"{video} ({len(s)} decoded, {n_sharp} locally sharp), fewer than "
                         f"frames.min_frames={cfg.min_frames}",
                         "record a longer, steadier video (slower motion, more light), or lower "
                         "frames.min_frames")
    out_w, out_h = output_size(info.width, info.height, cfg.max_side)
    extra = marker_frame_indices(s >= thr - 1e-9, kept, cfg.marker_frames)
    extra_set = set(extra)
    written = 0
    for index, image in progress(stream_frames(info, (out_w, out_h), select=kept + extra,
                                               log_path=log_path, threads=threads),
                                 "writing frames", total=len(kept) + len(extra)):
        if index in extra_set:
            scan.save_marker_frame(index, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        else:
            scan.save_frame(index, image)
            written += 1
    scan.save_frames_camera(output_camera(camera, out_w, out_h))
    times = np.arange(len(s)) / fps
    scan.save_report("frames", video_report(info, fps, score_size, (out_w, out_h), times, s,
                                                thr, kept, extra, reasons, cfg.window_s))
    plot_sharpness(scan.frames_plot, times, s, thr, kept,
                   f"{video.name}: {len(kept)} of {len(s)} frames selected", "time (s)")
    log.info("frames: kept %d of %d frames of %s (%dx%d)%s", len(kept), len(s), video.name,
             out_w, out_h, f", {len(extra)} more for the marker map" if extra else "")
    return {"frames": written, "decoded": len(s), "size": f"{out_w}x{out_h}",
            "rotation_deg": info.rotation, "marker_frames": len(extra)}


def _extract_stills(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput
                    ) -> dict[str, Any]:
    cfg = config.frames
    stills = list(scan_input.media)
    s, size = score_stills(stills, cfg.score_width)
    if size is None:
        raise InputError(f"no photos found in {scan_input.folder}", "add the photos")
    camera = frames_camera(scan_input.camera, stills[0], size[0], size[1], scan_input.camera_yaml)
    median, floor, keep, blurred = select_stills(stills, s, cfg.still_blur_ratio)
    if blurred:
        log.warning("frames: %d blurred photo(s) rejected (sharpness below %.0f%% of the median): "
                    "%s", len(blurred), 100 * cfg.still_blur_ratio, ", ".join(blurred))
    if len(keep) < cfg.min_frames:
        raise StageError("frames", f"only {len(keep)} sharp photos in {scan_input.folder} "
                         f"({len(s)} found, {len(blurred)} blurred), fewer than "
                         f"frames.min_frames={cfg.min_frames}",
                         "take more (sharp) photos around the limb, or lower frames.min_frames")
    out_w, out_h = output_size(size[0], size[1], cfg.max_side)
    for i in progress(keep, "writing frames"):
        scan.save_frame(i, still_frame(stills[i], size, (out_w, out_h)))
    scan.save_frames_camera(output_camera(camera, out_w, out_h))
    scan.save_report("frames", stills_report(stills, size, (out_w, out_h), s, median, floor,
                                                 keep, blurred))
    plot_sharpness(scan.frames_plot, np.arange(len(s), dtype=float), s,
                   np.full(len(s), floor), keep,
                   f"{len(keep)} of {len(s)} photos kept", "photo")
    return {"frames": len(keep), "decoded": len(s), "size": f"{out_w}x{out_h}",
            "rejected": len(blurred)}
