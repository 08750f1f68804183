"""The check's figures and verdict from a :class:`~limbscan.check.capture.Capture`.

Coverage: the azimuth x elevation histogram of the usable views (posed from markers and
not blurred) and the widest azimuth gap, pooled and per elevation band. Blur: the frames
under ``frames.window_min_ratio`` of the steady sharpness, and the stretches around marker
frames whose marker edges are blurred over :data:`~limbscan.check.limits.MAX_EDGE_BLUR_PX`;
as stage A keeps the sharpest frame of each of ``frames.target_frames`` slots, a slot
without a sharp frame is what a blurred run costs. Exposure: clipped and dark frames.
Markers: the marker frames without a marker pose. Distance: from the base centre.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .capture import Capture, View
from .limits import (
    ELEVATION_BANDS,
    ENVELOPE_QUANTILE,
    ENVELOPE_S,
    EXPOSURE_BRIGHT_MEAN,
    EXPOSURE_CLIP_FRACTION,
    EXPOSURE_DARK_MEAN,
    MAX_EDGE_BLUR_PX,
    CheckLimits,
)

AZIMUTH_BIN_DEG = 15.0
ELEVATION_BIN_DEG = 10.0


def widest_gap(azimuths: np.ndarray) -> tuple[float, float, float]:
    """(width, from, to) of the widest empty azimuth sector (degrees, counter-clockwise)."""
    a = np.sort(np.mod(np.asarray(azimuths, float), 360.0))
    if len(a) == 0:
        return 360.0, 0.0, 360.0
    if len(a) == 1:
        return 360.0, float(a[0]), float(a[0])
    d = np.diff(np.r_[a, a[0] + 360.0])
    k = int(np.argmax(d))
    return float(d[k]), float(a[k]), float(a[(k + 1) % len(a)])


def envelope(scores: np.ndarray, frames: int) -> np.ndarray:
    """The steady sharpness around each frame: the :data:`ENVELOPE_QUANTILE` of the scores
    within a centred window of ``frames`` (all frames: photos)."""
    n = len(scores)
    if frames >= n or n < 3:
        return np.full(n, np.quantile(scores, ENVELOPE_QUANTILE)) if n else scores
    half = max(1, frames // 2)
    padded = np.concatenate([np.full(half, np.nan), scores.astype(float), np.full(half, np.nan)])
    views = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)[:n]
    return np.asarray(np.nanquantile(views, ENVELOPE_QUANTILE, axis=1))


def runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) positions of every run of True."""
    out: list[tuple[int, int]] = []
    start = None
    for k, f in enumerate([*np.asarray(flags, bool).tolist(), False]):
        if f and start is None:
            start = k
        elif not f and start is not None:
            out.append((start, k - 1))
            start = None
    return out


def timecode(t: float) -> str:
    return f"{int(t // 60)}:{int(t % 60):02d}"


def span(cap: Capture, first: int, last: int) -> dict[str, Any]:
    """A run of frames (positions in the series) as times or photo names."""
    s = cap.series
    if s.time_s is not None:
        t0, t1 = float(s.time_s[first]), float(s.time_s[last]) + cap.step_s
        return {"from_s": round(t0, 2), "to_s": round(t1, 2),
                "text": f"{timecode(t0)}-{timecode(t1)}" if t1 - t0 >= 1.0
                else f"at {timecode(t0)}"}
    names = s.names[first:last + 1]
    return {"photos": names, "text": ", ".join(names[:4]) + (" ..." if len(names) > 4 else "")}


def _slots(n: int, cap: Capture, limits: CheckLimits) -> np.ndarray:
    """Stage A's slot of every frame (photos: one slot each)."""
    if cap.kind == "stills":
        return np.arange(n)
    k = max(1, min(limits.target_frames, n))
    return np.minimum((np.arange(n) * k) // n, k - 1)


def blur_figures(cap: Capture, limits: CheckLimits) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """The blur section, the per-frame sharp flags and the steady-sharpness envelope."""
    s = cap.series
    n = len(s.sharpness)
    window = n if cap.kind == "stills" else round(ENVELOPE_S / cap.step_s)
    env = envelope(s.sharpness, window)
    sharp = s.sharpness >= limits.sharp_ratio * env
    # a marker frame is the sharpest of its stretch: out-of-focus markers there blur it all
    pos = {int(i): k for k, i in enumerate(s.index.tolist())}
    measured = [f for f in cap.marker_frames if f.blur_px is not None and f.index in pos]
    defocused = [f for f in measured if f.blur_px > MAX_EDGE_BLUR_PX]  # type: ignore[operator]
    marker_pos = [pos[f.index] for f in measured]
    for f in defocused:
        k = marker_pos.index(pos[f.index])
        lo = (marker_pos[k - 1] + marker_pos[k]) // 2 + 1 if k > 0 else 0
        hi = (marker_pos[k] + marker_pos[k + 1]) // 2 if k + 1 < len(marker_pos) else n - 1
        sharp[lo:hi + 1] = False
    slot = _slots(n, cap, limits)
    n_slots = int(slot.max()) + 1 if n else 0
    slot_sharp = np.zeros(n_slots, bool)
    np.logical_or.at(slot_sharp, slot, sharp)
    frame_blurred = ~slot_sharp[slot]
    spans = [span(cap, a, b) for a, b in runs(frame_blurred)]
    section = {
        "sharp_fraction": round(float(sharp.mean()) if n else 0.0, 4),
        "slots": n_slots,
        "slots_without_sharp_frame": int((~slot_sharp).sum()),
        "blurred_fraction": round(float((~slot_sharp).mean()) if n_slots else 0.0, 4),
        "blurred_runs": spans,
        "marker_frames_measured": len(measured),
        "defocused_marker_frames": len(defocused),
        "defocused_fraction": round(len(defocused) / len(measured), 4) if measured else None,
        "median_edge_blur_px": (round(float(np.median([f.blur_px for f in measured])), 3)
                                if measured else None),
    }
    return section, sharp, env


def exposure_figures(cap: Capture, limits: CheckLimits) -> tuple[dict[str, Any], np.ndarray]:
    s = cap.series
    known = ~np.isnan(s.mean)
    over = known & (s.clipped > EXPOSURE_CLIP_FRACTION)
    dark = known & (s.mean < EXPOSURE_DARK_MEAN)
    bright = known & (s.mean > EXPOSURE_BRIGHT_MEAN)
    bad = over | dark | bright
    n = int(known.sum())
    spans = []
    for a, b in runs(bad):
        what = ("overexposed" if over[a:b + 1].mean() >= 0.5 else
                "too dark" if dark[a:b + 1].mean() >= 0.5 else "washed out")
        spans.append({**span(cap, a, b), "problem": what})
    section = {
        "frames_measured": n,
        "mean_grey_median": round(float(np.median(s.mean[known])), 1) if n else None,
        "clipped_fraction_median": round(float(np.median(s.clipped[known])), 4) if n else None,
        "bad_fraction": round(float(bad[known].mean()), 4) if n else 0.0,
        "overexposed_fraction": round(float(over[known].mean()), 4) if n else 0.0,
        "dark_fraction": round(float(dark[known].mean()), 4) if n else 0.0,
        "bad_runs": [r for r in spans if _long(r, cap, limits)],
    }
    return section, bad


def _long(span: dict[str, Any], cap: Capture, limits: CheckLimits) -> bool:
    """A run at least one of stage A's slots long (photos: any)."""
    if "from_s" not in span:
        return True
    return bool(span["to_s"] - span["from_s"] >= cap.duration_s / max(limits.target_frames, 1))


def coverage_figures(views: list[View]) -> dict[str, Any]:
    """Azimuth x elevation histogram and the widest azimuth gaps of ``views``."""
    az = np.array([v.azimuth_deg for v in views])
    el = np.array([v.elevation_deg for v in views])
    az_edges = np.arange(0.0, 360.0 + 1e-9, AZIMUTH_BIN_DEG)
    el_edges = np.arange(0.0, 90.0 + 1e-9, ELEVATION_BIN_DEG)
    hist, _, _ = np.histogram2d(np.clip(el, 0.0, 89.999), az, bins=[el_edges, az_edges])
    gap, g0, g1 = widest_gap(az)
    bands = []
    for lo, hi, name in ELEVATION_BANDS:
        sel = (el >= lo) & (el < hi)
        w, b0, b1 = widest_gap(az[sel])
        bands.append({"band": name, "elevation_deg": [lo, hi], "views": int(sel.sum()),
                      "max_gap_deg": round(w, 1), "gap_deg": [round(b0, 1), round(b1, 1)]})
    return {
        "views": len(views),
        "azimuth_bin_deg": AZIMUTH_BIN_DEG, "elevation_bin_deg": ELEVATION_BIN_DEG,
        "histogram": hist.astype(int).tolist(),
        "max_gap_deg": round(gap, 1), "gap_deg": [round(g0, 1), round(g1, 1)],
        "elevation_range_deg": ([round(float(el.min()), 1), round(float(el.max()), 1)]
                                if len(el) else None),
        "bands": bands,
    }
