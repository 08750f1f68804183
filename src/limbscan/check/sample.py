"""Reading a capture for the check: every frame (or photo) at the analysis size (the dense
stage's) scored as stage A scores it (sharpness) and for exposure, and the sharpest frame of
each slot searched for markers (:mod:`~limbscan.check.video` decodes videos); photos are
read reduced."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from limbscan.errors import InputError
from limbscan.frames.camera import frames_camera
from limbscan.frames.select import sharpness
from limbscan.frames.video import scaled_size
from limbscan.inputs import ScanInput, check_still

from .capture import Capture, FrameSeries, MarkerFrame
from .detect import QuickDetector, edge_stats, finish_blur, pose_views, undistort_tags
from .limits import CheckLimits


def analysis_size(width: int, height: int, side: int) -> tuple[int, int]:
    """``width`` x ``height`` with the longer side at most ``side`` (even numbers)."""
    if max(width, height) <= side:
        return width, height
    return scaled_size(width, height, round(width * side / max(width, height)))


def frame_stats(gray: np.ndarray, score_size: tuple[int, int]) -> tuple[float, float, float]:
    """Stage A's sharpness score at ``score_size``, the mean grey level and the fraction of
    pixels at 250 or above."""
    small = gray if gray.shape[1] == score_size[0] else cv2.resize(gray, score_size,
                                                                   interpolation=cv2.INTER_AREA)
    return sharpness(small), float(small.mean()), float(np.count_nonzero(small >= 250)) / small.size


def threaded(frames: Iterator[tuple[int, np.ndarray]], depth: int = 16
              ) -> Iterator[tuple[int, np.ndarray]]:
    """Decode ahead in a thread, so ffmpeg decodes while the markers are being detected."""
    q: queue.Queue[tuple[int, np.ndarray] | BaseException | None] = queue.Queue(depth)
    stop = threading.Event()

    def run() -> None:
        try:
            for item in frames:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.2)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    break
            q.put(None)
        except BaseException as exc:  # handed to the consumer
            q.put(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=10)


class Detections:
    """Marker detection on the sharpest frame of each slot of ``slot`` frames."""

    def __init__(self, detector: QuickDetector, K: np.ndarray, dist: np.ndarray | None,
                 slot: int, full_scale: float) -> None:
        self.detector, self.K, self.dist, self.slot = detector, K, dist, max(1, slot)
        self.full_scale = full_scale
        self.frames: list[MarkerFrame] = []
        self._best: tuple[float, int, float | None, str, np.ndarray] | None = None
        self._slot_id = -1

    def offer(self, position: int, score: float, index: int, time_s: float | None, name: str,
              gray: np.ndarray) -> None:
        slot_id = position // self.slot
        if slot_id != self._slot_id:
            self.flush()
            self._slot_id = slot_id
        if self._best is None or score > self._best[0]:
            self._best = (score, index, time_s, name, gray)

    def flush(self) -> None:
        if self._best is None:
            return
        _, index, time_s, name, gray = self._best
        self._best = None
        raw = self.detector.detect(gray)
        edges, cell = edge_stats(gray, list(raw.values()), self.detector.cells)
        sides = [float(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1).mean())
                 for q in raw.values()]
        self.frames.append(MarkerFrame(
            index, time_s, name, undistort_tags(raw, self.K, self.dist), edges, None, cell,
            float(np.median(sides)) * self.full_scale if sides else None))


_REDUCED = ((8, cv2.IMREAD_REDUCED_GRAYSCALE_8), (4, cv2.IMREAD_REDUCED_GRAYSCALE_4),
            (2, cv2.IMREAD_REDUCED_GRAYSCALE_2))


def _read_reduced(path: Path, full: tuple[int, int], side: int) -> np.ndarray:
    """A photo in grey, decoded at the largest JPEG reduction that keeps ``side``."""
    for factor, flag in _REDUCED:
        if max(full) // factor >= side:
            img = cv2.imread(str(path), flag)
            if img is not None:
                return img
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"photo {path} cannot be read",
                         "remove it or replace it with a JPEG/PNG that opens")
    return img


def upright_size(path: Path) -> tuple[int, int]:
    """A photo's size as OpenCV decodes it (EXIF orientation applied), from its header."""
    from PIL import Image

    w, h = check_still(path)
    with Image.open(path) as img:
        orientation = img.getexif().get(0x0112, 1)
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def read_stills(scan_input: ScanInput, limits: CheckLimits) -> Capture:
    """The capture of a scan folder's photos (each one scored and searched for markers)."""
    photos = list(scan_input.media)
    w, h = upright_size(photos[0])
    camera = frames_camera(scan_input.camera, photos[0], w, h, scan_input.camera_yaml)
    size = analysis_size(w, h, limits.analysis_side)
    score_size = scaled_size(size[0], size[1], limits.score_width)
    cam = camera.scaled(*size) if size != (camera.width, camera.height) else camera
    spec = scan_input.info.markers
    detector = QuickDetector(spec.dictionary, limits.marker_ids,
                             limits.min_marker_px * size[0] / w)
    dets = Detections(detector, cam.K, cam.dist if cam.has_distortion else None, 1, w / size[0])
    stats = []
    for pos, path in enumerate(photos):
        if upright_size(path) != (w, h):
            raise InputError(f"photo {path} is not {w}x{h} like {photos[0].name}",
                             "take all photos in one orientation and resolution, or remove "
                             "the odd ones")
        gray = _read_reduced(path, (w, h), max(size))
        if gray.shape[::-1] != size:
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        s = frame_stats(gray, score_size)
        stats.append(s)
        dets.offer(pos, s[0], pos, None, path.name, gray)
    dets.flush()
    finish_blur(dets.frames, w / size[0])
    arr = np.asarray(stats)
    series = FrameSeries(np.arange(len(photos)), None, arr[:, 0], arr[:, 1], arr[:, 2],
                         [p.name for p in photos])
    views, mapped = pose_views(dets.frames, cam.K, spec.size_mm)
    return Capture("stills", f"{len(photos)} photos", 0.0, (w, h), size, cam.fx, series,
                   dets.frames, views, mapped)
