"""Camera calibration from views of a ChArUco board (preferred) or a checkerboard.

Views come from a folder of images or from a video (frames sampled evenly). The
board is detected with sub-pixel corners. A view may show any part of the board
(real boards often fill more than the frame): it is used when it holds at least
``min_corners`` identified corners spread over two dimensions of the board. Views
that are blurred (Laplacian variance far below the median of the detected views)
are rejected; ``cv2.calibrateCameraExtended`` estimates the intrinsics; views whose
error stands out are dropped and the calibration redone once. Every rejected view is
listed with its reason. The result is written as the ``camera.yaml`` the pipeline
reads.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import yaml

from limbscan.errors import InputError, StageError
from limbscan.fileio import write_text
from limbscan.inputs import STILL_SUFFIXES, VIDEO_SUFFIXES, CameraIntrinsics
from limbscan.logs import progress
from limbscan.targets import CharucoSpec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BoardSpec:
    """The calibration board: ChArUco (squares and markers) or a plain checkerboard."""

    kind: Literal["charuco", "checkerboard"] = "charuco"
    squares_x: int = 9
    squares_y: int = 6
    square_mm: float = 28.0
    marker_mm: float = 20.0
    """ChArUco only."""
    dictionary: str = "DICT_5X5_100"
    """ChArUco only."""

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def charuco(self) -> CharucoSpec:
        return CharucoSpec(self.squares_x, self.squares_y, self.square_mm, self.marker_mm, self.dictionary)

    def describe(self) -> str:
        if self.kind == "charuco":
            return self.charuco().describe()
        return (f"--board checkerboard --squares {self.squares_x}x{self.squares_y} "
                f"--square-mm {self.square_mm:g}")


@dataclass
class CalibrationResult:
    camera: CameraIntrinsics
    rms_px: float
    per_view_px: dict[str, float]
    rejected: dict[str, str]
    coverage: float
    """Fraction of the cells of a 4x4 grid over the image that hold detected corners."""
    warnings: list[str] = field(default_factory=list)
    corners_per_view: dict[str, int] = field(default_factory=dict)
    """Identified board corners of every view used."""


class BoardDetector:
    def __init__(self, spec: BoardSpec) -> None:
        if spec.squares_x < 3 or spec.squares_y < 3:
            raise InputError(f"a {spec.squares_x}x{spec.squares_y} board is too small",
                             "give the number of squares across and down, e.g. --squares 9x6")
        self.spec = spec
        if spec.kind == "charuco":
            self.board = spec.charuco().board()
            self.detector = cv2.aruco.CharucoDetector(self.board)
        corners = [(x, y) for y in range(spec.squares_y - 1) for x in range(spec.squares_x - 1)]
        self.grid = np.array([[(x + 1) * spec.square_mm, (y + 1) * spec.square_mm, 0.0]
                              for x, y in corners], np.float32)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Object points (n, 3) and sub-pixel image points (n, 2) of one view, or None."""
        if self.spec.kind == "charuco":
            ch_corners, ch_ids, _, _ = self.detector.detectBoard(gray)
            if ch_ids is None or len(ch_ids) < 4:
                return None
            obj, img = self.board.matchImagePoints(list(ch_corners), ch_ids)
            return np.asarray(obj, np.float32).reshape(-1, 3), np.asarray(img, np.float32).reshape(-1, 2)
        pattern = (self.spec.squares_x - 1, self.spec.squares_y - 1)
        ok, corners = cv2.findChessboardCornersSB(gray, pattern,
                                                  flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        return self.grid.copy(), np.asarray(corners, np.float32).reshape(-1, 2)


def iter_views(source: Path, max_candidates: int = 150) -> Iterator[tuple[str, np.ndarray]]:
    """Grey views from a folder of images or a video (at most ``max_candidates`` frames,
    spread evenly over the video)."""
    source = Path(source)
    if source.is_dir():
        files = sorted(p for p in source.iterdir() if p.suffix.lower() in STILL_SUFFIXES)
        if not files:
            raise InputError(f"{source} holds no images ({'/'.join(s[1:] for s in STILL_SUFFIXES)})",
                             "give a folder of board photos or a video of the board")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"cannot read image {p}", "remove or replace the broken file")
            yield p.name, img
        return
    if not source.is_file():
        raise InputError(f"{source} does not exist", "give a folder of board photos or a video of the board")
    if source.suffix.lower() not in VIDEO_SUFFIXES:
        raise InputError(f"{source} is neither a folder of images nor a video",
                         f"give a folder or a {'/'.join(s[1:] for s in VIDEO_SUFFIXES)} file")
    import av

    try:
        with av.open(str(source)) as container:
            stream = container.streams.video[0]
            total = stream.frames or 0
            step = max(1, total // max_candidates) if total else 1
            for k, frame in enumerate(container.decode(stream)):
                if k % step == 0:
                    yield f"{source.stem}_{k:06d}", frame.to_ndarray(format="gray")
    except av.error.FFmpegError as exc:
        raise InputError(f"cannot decode video {source}: {exc}",
                         "re-encode it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4)") from exc


def _sharpness(gray: np.ndarray, pts: np.ndarray) -> float:
    x, y, w, h = cv2.boundingRect(pts.astype(np.float32))
    roi = gray[max(y, 0):y + h, max(x, 0):x + w]
    return float(cv2.Laplacian(roi, cv2.CV_64F).var()) if roi.size else 0.0


def coverage(points: list[np.ndarray], width: int, height: int, cells: int = 4) -> tuple[float, list[str]]:
    """Fraction of a ``cells`` x ``cells`` grid holding corners, and the empty image corners."""
    hit = np.zeros((cells, cells), bool)
    for p in points:
        cx = np.clip((p[:, 0] / width * cells).astype(int), 0, cells - 1)
        cy = np.clip((p[:, 1] / height * cells).astype(int), 0, cells - 1)
        hit[cy, cx] = True
    names = {(0, 0): "top-left", (0, cells - 1): "top-right", (cells - 1, 0): "bottom-left",
             (cells - 1, cells - 1): "bottom-right"}
    return float(hit.mean()), [n for (r, c), n in names.items() if not hit[r, c]]


def board_span(obj: np.ndarray) -> float:
    """The smaller extent (mm) of a view's corners on the board: 0 when they lie on one
    line, which fixes no homography."""
    xy = obj[:, :2] - obj[:, :2].mean(axis=0)
    return float(2.0 * np.linalg.svd(xy, compute_uv=False)[-1] / np.sqrt(len(xy))) if len(xy) > 1 else 0.0


def calibrate(source: Path, spec: BoardSpec, model: Literal["OPENCV", "PINHOLE"] = "OPENCV",
              fix_k3: bool = True, min_views: int = 10, max_views: int = 60,
              min_corners: int = 12, blur_ratio: float = 0.3) -> CalibrationResult:
    """Calibrate a camera from the board views in ``source`` (folder or video).

    ``min_corners``: a view needs at least this many identified corners (any part of
    the board; 12 fix the eight parameters of its homography with margin against
    corner noise), spanning at least one square in both directions."""
    detector = BoardDetector(spec)
    found: list[tuple[str, np.ndarray, np.ndarray, float]] = []
    rejected: dict[str, str] = {}
    size: tuple[int, int] | None = None
    for name, gray in progress(iter_views(source), "detecting the board"):
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif (gray.shape[1], gray.shape[0]) != size:
            raise InputError(f"{name} is {gray.shape[1]}x{gray.shape[0]} but the first view is "
                             f"{size[0]}x{size[1]}", "calibrate each camera/resolution separately")
        det = detector.detect(gray)
        if det is None:
            rejected[name] = "board not found"
            continue
        obj, img = det
        if len(obj) < min_corners:
            rejected[name] = f"only {len(obj)} corners identified (need {min_corners})"
            continue
        if board_span(obj) < spec.square_mm:
            rejected[name] = f"its {len(obj)} corners lie along one line of the board"
            continue
        found.append((name, obj, img, _sharpness(gray, img)))
    if size is None:
        raise InputError(f"no views in {source}", "give board photos or a video of the board")
    if found:
        median_sharp = float(np.median([f[3] for f in found]))
        for name, *_, s in found:
            if s < blur_ratio * median_sharp:
                rejected[name] = f"blurred (sharpness {s:.0f} < {blur_ratio} x median {median_sharp:.0f})"
        found = [f for f in found if f[0] not in rejected]
    if len(found) > max_views:
        keep = np.linspace(0, len(found) - 1, max_views).round().astype(int)
        found = [found[k] for k in sorted(set(keep.tolist()))]
    if len(found) < min_views:
        raise _too_few_views(found, rejected, source, spec, min_views, min_corners)
    flags = 0
    if model == "PINHOLE":
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    elif fix_k3:
        flags |= cv2.CALIB_FIX_K3
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)

    def run(views: list[tuple[str, np.ndarray, np.ndarray, float]]) -> tuple[float, np.ndarray, np.ndarray,
                                                                               np.ndarray]:
        calib: Any = cv2.calibrateCameraExtended
        rms, K, dist, _, _, _, _, per_view = calib(
            [v[1] for v in views], [v[2] for v in views], size, None, None, flags=flags, criteria=criteria)
        return float(rms), K, dist.ravel(), per_view.ravel()

    rms, K, dist, per_view = run(found)
    limit = max(3.0 * float(np.median(per_view)), 1.0)
    outliers = [v[0] for v, e in zip(found, per_view, strict=True) if e > limit]
    if outliers and len(found) - len(outliers) >= min_views:
        for n in outliers:
            rejected[n] = f"reprojection error above {limit:.2f} px"
        found = [v for v in found if v[0] not in outliers]
        rms, K, dist, per_view = run(found)
    d = np.zeros(5)
    d[:min(5, len(dist))] = dist[:5]
    cam = CameraIntrinsics(model, size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                           float(K[1, 2]), *(float(v) for v in (d if model == "OPENCV" else np.zeros(5))))
    cov, empty = coverage([v[2] for v in found], size[0], size[1])
    warnings = []
    if empty:
        warnings.append(f"no board corners near the {', '.join(empty)} corner(s) of the image: distortion "
                        "there is extrapolated; add views with the board near the image corners")
    if cov < 0.75:
        warnings.append(f"board corners cover only {100 * cov:.0f} % of the image; move the board "
                        "around the whole frame")
    if rms > 1.0:
        warnings.append(f"RMS reprojection error {rms:.2f} px is high (blur, a warped board, or a wrong "
                        "square size)")
    for w in warnings:
        log.warning("%s", w)
    return CalibrationResult(cam, rms, {v[0]: float(e) for v, e in zip(found, per_view, strict=True)},
                             rejected, cov, warnings, {v[0]: len(v[1]) for v in found})


def _too_few_views(found: list[Any], rejected: dict[str, str], source: Path, spec: BoardSpec,
                   min_views: int, min_corners: int) -> StageError:
    """The error for too few usable views, naming what the views lacked."""
    reasons = {"no board": sum(r == "board not found" for r in rejected.values()),
               "too few corners": sum(r.startswith("only ") for r in rejected.values()),
               "corners on one line": sum("one line" in r for r in rejected.values()),
               "blurred": sum(r.startswith("blurred") for r in rejected.values())}
    counts = ", ".join(f"{n} {what}" for what, n in reasons.items() if n)
    total = len(found) + len(rejected)
    if reasons["no board"] == max(reasons.values()):
        hint = (f"check --board/--squares/--dictionary/--square-mm/--marker-mm ({spec.describe()}) "
                "against the printed board")
    elif reasons["too few corners"] == max(reasons.values()):
        hint = (f"film the board from farther away or sharper so that each view shows at least "
                f"{min_corners} corners, or lower --min-corners")
    else:
        hint = "film the board sharply from many angles, holding the camera still"
    return StageError("calibrate", f"the board was usable in only {len(found)} of {total} views of "
                                   f"{source} (need {min_views}; {counts or 'no views'})", hint)


def write_camera_yaml(path: Path, result: CalibrationResult, spec: BoardSpec, source: Path) -> None:
    """``camera.yaml`` as the pipeline reads it, with how it was made as comments."""
    header = (f"# limbscan calibrate: {source.name}, {spec.kind} {spec.squares_x}x{spec.squares_y} "
              f"squares of {spec.square_mm:g} mm\n"
              f"# {len(result.per_view_px)} views, RMS reprojection error {result.rms_px:.3f} px, "
              f"coverage {100 * result.coverage:.0f} %\n")
    write_text(path, header + yaml.safe_dump(result.camera.to_yaml_dict(), sort_keys=False))
