"""Stage A `frames`: sharp, well-spread, upright frames from a video or a set of stills.

Video: a first decode streams small grey frames through ffmpeg's rawvideo pipe and
scores each one (variance of the Laplacian); nothing is written while scoring. A
frame survives when it is locally sharp: at least the ``window_quantile`` of the
sharpness within a moving window of ``window_s`` seconds, and at least
``window_min_ratio`` of the window's sharpest frame. The video is then cut into
``target_frames`` equal slots and the sharpest surviving frame of each slot is kept
(picks closer than ``min_spacing`` of a slot give way to the sharper one). A
second decode writes only the kept frames, full size (or ``max_side``), and, with
``marker_frames``, up to that many of the other locally sharp frames in grey for the
marker stage (evenly spread over the rest).

Stills: each photo is scored the same way; photos below ``still_blur_ratio`` of the
median sharpness are rejected with a warning that lists them. OpenCV applies the
EXIF orientation, ffmpeg the video's rotation metadata, so frames are upright.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import FramesConfig, PipelineConfig
from limbscan.errors import InputError, StageError, ToolError
from limbscan.fileio import atomic_path, write_image, write_json
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.logs import progress
from limbscan.scanfolder import ScanFolder
from limbscan.video import probe_video, scaled_size, stream_frames

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- scoring


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grey image (higher = sharper)."""
    lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=3)
    return float(lap.var())


def score_image(image: np.ndarray, score_width: int) -> float:
    """Sharpness of a BGR or grey image on a copy downscaled to ``score_width``."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape[:2]
    if 0 < score_width < w:
        size = scaled_size(w, h, score_width)
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
    return sharpness(gray)


# --------------------------------------------------------------------------- selection


def window_thresholds(scores: np.ndarray, window: int, quantile: float, min_ratio: float
                      ) -> np.ndarray:
    """Per-frame local threshold: max(quantile, min_ratio * max) over a centred window."""
    n = len(scores)
    half = max(1, window // 2)
    padded = np.concatenate([np.full(half, np.nan), scores.astype(float), np.full(half, np.nan)])
    views = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)[:n]
    q = np.nanquantile(views, quantile, axis=1)
    m = np.nanmax(views, axis=1)
    return np.asarray(np.maximum(q, min_ratio * m))


def select_frames(scores: np.ndarray, fps: float, cfg: FramesConfig
                  ) -> tuple[list[int], np.ndarray, list[str]]:
    """Choose frames: locally sharp, then the sharpest one per time slot.

    Returns the selected positions, the per-frame thresholds and a reason per frame.
    """
    n = len(scores)
    window = max(3, round(cfg.window_s * (fps if fps > 0 else 30.0)))
    thr = window_thresholds(scores, window, cfg.window_quantile, cfg.window_min_ratio)
    sharp = scores >= thr - 1e-9
    reasons = ["selected" if s else "below the local sharpness threshold" for s in sharp]
    slots = max(1, min(cfg.target_frames, n))
    edges = np.linspace(0, n, slots + 1)
    picks: list[int] = []
    for k in range(slots):
        lo, hi = int(np.ceil(edges[k])), int(np.ceil(edges[k + 1]))
        cand = [i for i in range(lo, min(hi, n)) if sharp[i]]
        if cand:
            picks.append(max(cand, key=lambda i: scores[i]))
    min_gap = cfg.min_spacing * n / slots
    kept: list[int] = []
    for i in picks:
        if kept and i - kept[-1] < min_gap:
            if scores[i] > scores[kept[-1]]:
                reasons[kept[-1]] = "too close to a sharper kept frame"
                kept[-1] = i
            else:
                reasons[i] = "too close to a sharper kept frame"
            continue
        kept.append(i)
    chosen = set(kept)
    for i in range(n):
        if sharp[i] and i not in chosen and reasons[i] == "selected":
            reasons[i] = "a sharper frame was kept in its slot"
    return kept, thr, reasons


def marker_frame_indices(sharp: np.ndarray, kept: Sequence[int], limit: int) -> list[int]:
    """Up to ``limit`` locally sharp frames that were not kept, evenly spread over them."""
    if limit <= 0:
        return []
    kept_set = set(kept)
    rest = [i for i in np.flatnonzero(sharp).tolist() if i not in kept_set]
    if len(rest) > limit:
        rest = [rest[k] for k in np.unique(np.linspace(0, len(rest) - 1, limit).round().astype(int))]
    return rest


# --------------------------------------------------------------------------- camera


def frames_camera(camera: CameraIntrinsics, source: Path, width: int, height: int,
                  camera_yaml: Path) -> CameraIntrinsics:
    """Intrinsics for upright frames of ``width`` x ``height`` (scaled when the size differs)."""
    if (camera.width, camera.height) == (width, height):
        return camera
    if (camera.width, camera.height) == (height, width):
        raise InputError(
            f"{camera_yaml} describes {camera.width}x{camera.height} images but the upright "
            f"frames of {source.name} are {width}x{height} (rotation metadata or EXIF "
            "orientation turned them)",
            f"calibrate the camera on upright {width}x{height} frames (limbscan calibrate), or "
            "rotate camera.yaml: swap width/height and fx/fy and move cx, cy with the rotation")
    if abs(camera.width / camera.height - width / height) > 0.01:
        raise InputError(
            f"{camera_yaml} describes {camera.width}x{camera.height} images but {source.name} "
            f"gives {width}x{height} frames (a different aspect ratio)",
            "use the camera.yaml calibrated for this camera mode (resolution/crop)")
    log.info("scaling %s from %dx%d to the %dx%d frames", camera_yaml.name, camera.width,
             camera.height, width, height)
    return camera.scaled(width, height)


def output_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    if max_side <= 0 or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


# --------------------------------------------------------------------------- plot


def plot_sharpness(path: Path, times: np.ndarray, scores: np.ndarray, thr: np.ndarray | None,
                   selected: Sequence[int], title: str, xlabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 3.6), dpi=100)
    ax.plot(times, scores, lw=0.8, color="0.4", label="sharpness (Laplacian variance)")
    if thr is not None:
        ax.plot(times, thr, lw=0.8, color="tab:orange", label="local threshold")
    sel = np.asarray(list(selected), dtype=int)
    if len(sel):
        ax.scatter(times[sel], scores[sel], s=12, color="tab:green", zorder=3,
                   label=f"selected ({len(sel)})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("sharpness")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


# --------------------------------------------------------------------------- stage


def extract_frames(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    """Stage A: write the selected frames, their intrinsics, a report and a plot."""
    cfg = config.frames
    if cfg.target_frames < 1 or cfg.min_frames < 1:
        raise InputError("frames.target_frames and frames.min_frames must be at least 1",
                         "fix the frames section of the config")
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
    scores: list[float] = []
    threads = config.runtime.n_threads()
    try:
        for _, gray in progress(stream_frames(info, score_size, gray=True, log_path=log_path,
                                              threads=threads),
                                "scoring frames", total=info.n_frames):
            scores.append(sharpness(gray))
    except ToolError as exc:
        if not scores:
            raise InputError(f"no frames could be decoded from {video} ({exc.one_line()})",
                             "check that the video plays; re-export it as H.264 mp4") from exc
        log.warning("decoding %s stopped after %d frames: %s", video.name, len(scores),
                    exc.one_line())
    if not scores:
        raise InputError(f"no frames could be decoded from {video}",
                         "check that the video plays and is not empty; re-export it as H.264 mp4")
    s = np.asarray(scores)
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
            write_image(scan.marker_frame_path(index), cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        else:
            write_image(scan.frame_path(index), image)
            written += 1
    out_cam = camera.scaled(out_w, out_h) if (out_w, out_h) != (camera.width, camera.height) \
        else camera
    write_json(scan.frames_camera, out_cam.to_yaml_dict())
    times = np.arange(len(s)) / fps
    kept_set = set(kept)
    report = {
        "kind": "video", "source": video.name, "fps": fps, "rotation_deg": info.rotation,
        "upright_size": [info.width, info.height], "frame_size": [out_w, out_h],
        "score_size": list(score_size), "decoded": len(s), "locally_sharp": n_sharp,
        "selected": len(kept), "window_frames": max(3, round(cfg.window_s * fps)),
        "selected_indices": kept, "marker_frame_indices": extra,
        "frames": [{"index": i, "time_s": round(float(times[i]), 4),
                    "sharpness": round(float(s[i]), 3), "threshold": round(float(thr[i]), 3),
                    "selected": i in kept_set, "reason": reasons[i]} for i in range(len(s))],
    }
    write_json(scan.frames_report, report)
    plot_sharpness(scan.frames_plot, times, s, thr, kept,
                   f"{video.name}: {len(kept)} of {len(s)} frames selected", "time (s)")
    log.info("frames: kept %d of %d frames of %s (%dx%d)%s", len(kept), len(s), video.name,
             out_w, out_h, f", {len(extra)} more for the marker map" if extra else "")
    return {"frames": written, "decoded": len(s), "size": f"{out_w}x{out_h}",
            "rotation_deg": info.rotation, "marker_frames": len(extra)}


def _read_still(path: Path) -> np.ndarray:
    # IMREAD_COLOR applies the EXIF orientation, so the image is upright.
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"photo {path} cannot be read",
                         "remove it or replace it with a JPEG/PNG that opens")
    return image


def _extract_stills(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput
                    ) -> dict[str, Any]:
    cfg = config.frames
    stills = list(scan_input.media)
    scores: list[float] = []
    size: tuple[int, int] | None = None
    for path in progress(stills, "scoring photos"):
        image = _read_still(path)
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InputError(f"photo {path} is {w}x{h} (upright) but {stills[0].name} is "
                             f"{size[0]}x{size[1]}",
                             "take all photos in one orientation and resolution, or remove the "
                             "odd ones")
        scores.append(score_image(image, cfg.score_width))
    if size is None:
        raise InputError(f"no photos found in {scan_input.folder}", "add the photos")
    camera = frames_camera(scan_input.camera, stills[0], size[0], size[1], scan_input.camera_yaml)
    s = np.asarray(scores)
    median = float(np.median(s))
    floor = cfg.still_blur_ratio * median
    keep = [i for i in range(len(s)) if s[i] >= floor]
    blurred = [stills[i].name for i in range(len(s)) if s[i] < floor]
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
        image = _read_still(stills[i])
        if (out_w, out_h) != size:
            image = cv2.resize(image, (out_w, out_h), interpolation=cv2.INTER_AREA)
        write_image(scan.frame_path(i), image)
    out_cam = camera.scaled(out_w, out_h) if (out_w, out_h) != (camera.width, camera.height) \
        else camera
    write_json(scan.frames_camera, out_cam.to_yaml_dict())
    kept_set = set(keep)
    write_json(scan.frames_report, {
        "kind": "stills", "source": [p.name for p in stills], "upright_size": list(size),
        "frame_size": [out_w, out_h], "median_sharpness": median, "blur_floor": floor,
        "decoded": len(s), "selected": len(keep), "selected_indices": keep, "rejected": blurred,
        "frames": [{"index": i, "source": stills[i].name, "sharpness": round(float(s[i]), 3),
                    "selected": i in kept_set,
                    "reason": "selected" if i in kept_set else "blurred (below the floor)"}
                   for i in range(len(s))],
    })
    plot_sharpness(scan.frames_plot, np.arange(len(s), dtype=float), s,
                   np.full(len(s), floor), keep,
                   f"{len(keep)} of {len(s)} photos kept", "photo")
    return {"frames": len(keep), "decoded": len(s), "size": f"{out_w}x{out_h}",
            "rejected": len(blurred)}

