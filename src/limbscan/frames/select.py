"""Frame scoring (variance of the Laplacian) and the choice of sharp, well-spread frames
of a video (see :mod:`limbscan.frames`)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import FramesConfig
from limbscan.errors import InputError, ToolError
from limbscan.frames.video import VideoInfo, scaled_size, stream_frames
from limbscan.logs import progress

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


def score_video(info: VideoInfo, score_size: tuple[int, int], log_path: Path, threads: int
                ) -> np.ndarray:
    """Sharpness of every frame of a video, decoded in grey at ``score_size``.

    A decode that fails part-way keeps the frames scored so far (with a warning)."""
    video = info.path
    scores: list[float] = []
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
    check_decoded(video, len(scores), expected_frames(info))
    return np.asarray(scores)


MIN_DECODED_FRACTION = 0.5
"""Fewer decoded frames than this fraction of what the container declares: an error."""


def expected_frames(info: VideoInfo) -> int | None:
    """The frames the container declares (its frame count, else duration x rate)."""
    if info.n_frames:
        return int(info.n_frames)
    if info.duration_s and info.fps > 0:
        return round(info.duration_s * info.fps)
    return None


def check_decoded(video: Path, decoded: int, expected: int | None) -> None:
    """A video that decodes to fewer frames than it declares is damaged (cut short, a
    broken upload): under half of them is an error, any shortfall over 2 % a warning."""
    if not expected or decoded >= 0.98 * expected:
        return
    if decoded < MIN_DECODED_FRACTION * expected:
        raise InputError(f"{video} decodes to only {decoded} of the {expected} frames it "
                         "declares: the file is truncated or damaged",
                         "copy the original video from the phone again (or re-export it)")
    log.warning("%s decodes to %d of the %d frames it declares (%.0f %%): the file may be "
                "truncated; the scan uses the frames it has", video.name, decoded, expected,
                100.0 * decoded / expected)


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


# --------------------------------------------------------------------------- report


def video_report(info: VideoInfo, fps: float, score_size: tuple[int, int],
                 frame_size: tuple[int, int], times: np.ndarray, s: np.ndarray, thr: np.ndarray,
                 kept: list[int], extra: list[int], reasons: list[str], window_s: float
                 ) -> dict[str, Any]:
    """Stage frames' report on a video: sizes, counts and every frame's score and fate."""
    kept_set = set(kept)
    return {
        "kind": "video", "source": info.path.name, "fps": fps, "rotation_deg": info.rotation,
        "upright_size": [info.width, info.height], "frame_size": list(frame_size),
        "score_size": list(score_size), "decoded": len(s),
        "locally_sharp": int(np.sum(s >= thr - 1e-9)),
        "selected": len(kept), "window_frames": max(3, round(window_s * fps)),
        "selected_indices": kept, "marker_frame_indices": extra,
        "frames": [{"index": i, "time_s": round(float(times[i]), 4),
                    "sharpness": round(float(s[i]), 3), "threshold": round(float(thr[i]), 3),
                    "selected": i in kept_set, "reason": reasons[i]} for i in range(len(s))],
    }
