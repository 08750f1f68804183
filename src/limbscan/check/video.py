"""Decoding a video for the check, as little of it as the coverage needs.

Decoding is the check's floor: a 2-minute 1080p H.264 video takes about a minute of CPU to
decode in full, whatever is done with the frames. Phones write a keyframe every second or
so, and a keyframe decodes alone (``-skip_frame nokey``), so the check first reads the
keyframes only (listed from the container's packets without decoding anything). When their
views are close enough together (consecutive camera directions within half the dense
stage's pair angle, :data:`MAX_KEYFRAME_STEP_FRACTION`), they are the sample; otherwise (an
encoder with keyframes seconds apart, or a fast walk) every frame is decoded, one pass at
the analysis size, as stage A scores them.
"""

from __future__ import annotations

import logging
import math
import subprocess
from collections.abc import Iterator

import numpy as np

from limbscan.errors import InputError, ToolError
from limbscan.frames.camera import frames_camera
from limbscan.frames.select import check_decoded, expected_frames
from limbscan.frames.video import VideoInfo, probe_video, scaled_size, stream_frames
from limbscan.inputs import ScanInput
from limbscan.scanfolder import frame_name
from limbscan.tools import find_tool

from .capture import Capture, FrameSeries, View
from .detect import QuickDetector, finish_blur, pose_views
from .limits import DETECT_FRAMES, CheckLimits
from .sample import Detections, analysis_size, frame_stats, threaded

log = logging.getLogger(__name__)

MIN_KEYFRAMES = 40
"""Fewer keyframes than this are not tried as the sample (a 2-minute video with keyframes
3 s apart or more)."""

MAX_KEYFRAME_STEP_FRACTION = 0.5
"""The keyframes are the sample when 95 % of the steps between consecutive posed keyframes
turn the view by at most this fraction of ``dense.pair_angle_max_deg`` (and at least half
of them are posed): a gap as wide as the pair angle then still shows."""


def keyframe_times(info: VideoInfo) -> list[float] | None:
    """The keyframes' times (s) from the container's packets (nothing is decoded); None when
    ffprobe is missing or does not say."""
    ffprobe = find_tool("ffprobe", required=False)
    if ffprobe is None:
        return None
    argv = [str(ffprobe), "-v", "error", "-select_streams", "v:0", "-show_entries",
            "packet=pts_time,flags", "-of", "csv=p=0", str(info.path)]
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        return None
    times = []
    for line in proc.stdout.splitlines():
        pts, _, flags = line.partition(",")
        if "K" in flags:
            try:
                times.append(float(pts))
            except ValueError:
                return None
    return sorted(times)


def stream_keyframes(info: VideoInfo, size: tuple[int, int], times: list[float],
                     threads: int = 0) -> Iterator[tuple[int, np.ndarray]]:
    """Decode only the keyframes, grey at ``size``: yields ``(source frame index, image)``,
    the index from each keyframe's time ``times``."""
    fps = info.fps if info.fps > 0 else 30.0
    start = times[0] if times else 0.0
    frames = stream_frames(info, size, gray=True, threads=threads, keyframes_only=True)
    for (_, gray), t in zip(frames, times, strict=False):
        yield round((t - start) * fps), gray


def _steps_deg(views: list[View]) -> np.ndarray:
    """Angles (deg) between the view directions of consecutive posed views."""
    dirs = []
    for v in views:
        if v.posed:
            a, e = math.radians(v.azimuth_deg), math.radians(v.elevation_deg)
            dirs.append((math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)))
    d = np.asarray(dirs)
    if len(d) < 2:
        return np.array([180.0])
    return np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], axis=1), -1.0, 1.0)))


def keyframes_suffice(cap: Capture, limits: CheckLimits) -> bool:
    """Whether the keyframes sample the path densely enough (:data:`MAX_KEYFRAME_STEP_FRACTION`)."""
    views = cap.views
    if not views or sum(v.posed for v in views) < 0.5 * len(views):
        return False
    step = float(np.percentile(_steps_deg(views), 95))
    log.debug("check: keyframe steps, 95th percentile %.1f deg", step)
    return step <= MAX_KEYFRAME_STEP_FRACTION * limits.pair_angle_deg


def read_video(scan_input: ScanInput, limits: CheckLimits, threads: int = 0) -> Capture:
    """The capture of a scan folder's video: its keyframes when they suffice, else every
    frame."""
    video = scan_input.video
    info = probe_video(video)
    keys = keyframe_times(info)
    if keys is not None and len(keys) >= MIN_KEYFRAMES:
        try:
            cap = _read(scan_input, info, limits, threads, keys)
        except (ToolError, InputError) as exc:
            log.debug("check: keyframes could not be read (%s); decoding every frame", exc)
        else:
            if keyframes_suffice(cap, limits):
                return cap
            log.info("check: the %d keyframes are too far apart; decoding every frame",
                     len(keys))
    return _read(scan_input, info, limits, threads, None)


def _read(scan_input: ScanInput, info: VideoInfo, limits: CheckLimits, threads: int,
          keys: list[float] | None) -> Capture:
    video = info.path
    camera = frames_camera(scan_input.camera, video, info.width, info.height,
                           scan_input.camera_yaml)
    size = analysis_size(info.width, info.height, limits.analysis_side)
    score_size = scaled_size(size[0], size[1], limits.score_width)
    cam = camera.scaled(*size) if size != (camera.width, camera.height) else camera
    fps = info.fps if info.fps > 0 else 30.0
    expected = len(keys) if keys is not None else expected_frames(info)
    spec = scan_input.info.markers
    detector = QuickDetector(spec.dictionary, limits.marker_ids,
                             limits.min_marker_px * size[0] / info.width)
    dets = Detections(detector, cam.K, cam.dist if cam.has_distortion else None,
                      math.ceil((expected or DETECT_FRAMES) / DETECT_FRAMES), info.width / size[0])
    frames = (stream_keyframes(info, size, keys, threads) if keys is not None
              else stream_frames(info, size, gray=True, threads=threads))
    index: list[int] = []
    stats: list[tuple[float, float, float]] = []
    try:
        for pos, (i, gray) in enumerate(threaded(frames)):
            s = frame_stats(gray, score_size)
            index.append(i)
            stats.append(s)
            dets.offer(pos, s[0], i, i / fps, frame_name(i), gray)
    except ToolError as exc:
        if not stats:
            raise InputError(f"no frames could be decoded from {video} ({exc.one_line()})",
                             "check that the video plays; re-export it as H.264 mp4") from exc
        log.warning("decoding %s stopped after %d frames: %s", video.name, len(stats),
                    exc.one_line())
    dets.flush()
    finish_blur(dets.frames, info.width / size[0])
    if not stats:
        raise InputError(f"no frames could be decoded from {video}",
                         "check that the video plays and is not empty; re-export it as H.264 mp4")
    if keys is None:
        check_decoded(video, len(stats), expected)
    arr = np.asarray(stats)
    idx = np.asarray(index)
    series = FrameSeries(idx, idx / fps, arr[:, 0], arr[:, 1], arr[:, 2])
    views, mapped = pose_views(dets.frames, cam.K, spec.size_mm)
    length = info.duration_s if info.duration_s else (expected_frames(info) or 0) / fps
    return Capture("video", video.name, fps, (info.width, info.height), size, cam.fx, series,
                   dets.frames, views, mapped,
                   decoded="keyframes" if keys is not None else "all frames",
                   length_s=length or None)
