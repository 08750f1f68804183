"""Marker detection over a scan's frames: every frame's corners, their standard errors and
outline dilation; the scan's median dilation for the frames that could not measure their
own; and the dictionary to suggest when the configured one finds nothing."""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.inputs import CameraIntrinsics
from limbscan.markers.detect import MarkerDetector
from limbscan.markers.geometry import FrameObservations
from limbscan.markers.refine import remove_dilation

log = logging.getLogger(__name__)

# dictionaries tried (on a few frames) to suggest a fix when the configured one finds nothing
_SUGGEST = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000",
            "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


@dataclass
class Detections:
    """The markers found in a scan's frames, per frame name."""

    observations: dict[str, FrameObservations] = field(default_factory=dict)
    sigmas: dict[str, dict[int, float]] = field(default_factory=dict)
    """Standard error (px) of each tag's corners."""
    rejects: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    """The rejected detections, for the frames that had any."""
    dilations: dict[str, float] = field(default_factory=dict)
    """Outline dilation (px), for the frames that measured it."""


def detect_all(images: Iterable[tuple[str, np.ndarray]], detector: MarkerDetector,
               camera: CameraIntrinsics) -> Detections:
    """The markers in every (frame name, grey image) of ``images``, corners undistorted
    with ``camera``'s distortion model (when it has one)."""
    K, dist = camera.K, camera.dist
    out = Detections()
    for name, img in images:
        result = detector.detect(img, K, dist if camera.has_distortion else None)
        out.observations[name] = result.tags
        out.sigmas[name] = result.sigma
        if result.dilation_px is not None:
            out.dilations[name] = result.dilation_px
        if result.rejected:
            out.rejects[name] = result.rejected
    return out


def suggest_dictionary(frames: list[Path], current: str) -> str | None:
    """The first dictionary of ``_SUGGEST`` other than ``current`` that finds two markers in
    one of a few of ``frames`` (None: none does)."""
    for name in _SUGGEST:
        if name == current:
            continue
        det = MarkerDetector(name)
        for path in frames[:: max(1, len(frames) // 5)][:5]:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is not None and len(det.detect(img).tags) >= 2:
                return name
    return None


def fill_dilation(observations: dict[str, FrameObservations], dilations: dict[str, float],
                  camera: CameraIntrinsics | None = None) -> dict[str, Any]:
    """Give the frames whose own outline dilation could not be measured (markers too
    small or too oblique for the inner border edges) the scan's median: one camera,
    one tone curve, one print (applied through ``camera``'s distortion, as measured)."""
    lens = (camera.K, camera.dist) if camera is not None and camera.has_distortion else None
    report: dict[str, Any] = {"frames_measured": len(dilations), "frames_given_median": 0,
                              "median_px": None}
    if not dilations:
        log.warning("the markers' outline dilation could not be measured in any frame "
                    "(markers too small); corners are left uncorrected")
        return report
    median = float(np.median(list(dilations.values())))
    report["median_px"] = round(median, 4)
    report["p10_p90_px"] = [round(float(v), 4) for v in np.percentile(list(dilations.values()), [10, 90])]
    for name, tags in observations.items():
        if tags and name not in dilations:
            observations[name] = remove_dilation(tags, median, lens)
            report["frames_given_median"] += 1
    log.info("marker outline dilation %.3f px (median of %d frames; given to %d more)",
             median, len(dilations), report["frames_given_median"])
    return report

