"""ArUco marker maps: detection, per-tag and multi-tag PnP, incremental map building,
joint optimisation of all tag and camera poses, and the marker frame.

The workflow follows the idea of pytagmapper: every tag is a rigid square of known
side with its own 6-DoF pose, every image a camera with its own 6-DoF pose, and all
of them are optimised together by minimising the reprojection error of the tag
corners (``scipy.optimize.least_squares`` with a sparse Jacobian and a robust loss).

Conventions
-----------
* A tag's own frame has its centre at the origin, x to the right, y up and z out of
  the printed face (toward the camera); its corners in ArUco order (TL, TR, BR, BL)
  are ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)``.
* Poses are 4x4 matrices. ``tags[i]`` maps tag ``i``'s frame to the map frame;
  ``cameras[name]`` maps the map frame to the camera (x_cam = R X + t, OpenCV).
* Corner observations are undistorted pixel coordinates of a pinhole camera ``K``
  (OpenCV convention: pixel centres at integers).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from limbscan import srgb
from limbscan.errors import ConfigError

log = logging.getLogger(__name__)

Corners = np.ndarray  # (4, 2) float64, ArUco order
FrameObservations = dict[int, Corners]


# ---------------------------------------------------------------------------- dictionaries
def dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco/AprilTag dictionaries."""
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and
                  isinstance(getattr(cv2.aruco, n), int))


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary called ``name`` (e.g. ``DICT_4X4_50``)."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise ConfigError(f"unknown ArUco dictionary '{name}'",
                          f"use one of OpenCV's predefined names, e.g. {', '.join(dictionary_names()[:6])}")
    return cv2.aruco.getPredefinedDictionary(value)


def dictionary_size(dictionary: cv2.aruco.Dictionary) -> int:
    return int(dictionary.bytesList.shape[0])


def square_points(size: float) -> np.ndarray:
    """Corners of a tag of side ``size`` in its own frame, ArUco order (TL, TR, BR, BL)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


# ---------------------------------------------------------------------------- detection
@dataclass
class DetectionResult:
    """Markers found in one image (corners undistorted when a distortion model is given)."""

    tags: FrameObservations = field(default_factory=dict)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    sigma: dict[int, float] = field(default_factory=dict)
    """Standard error (px) of each tag's corners, from its edge fits."""
    dilation_px: float | None = None
    """Outward shift of the black outlines removed from the corners (None: not estimated)."""


class MarkerDetector:
    """ArUco detection with sub-pixel corner refinement and sanity checks.

    A detection is rejected when its id is not among ``expected_ids`` (when given),
    when the same id appears twice in one image, or when its quad is degenerate (not
    convex, a side shorter than ``min_side_px``, a side ratio under ``min_side_ratio``, cells
    thinner than ``min_cell_px``) or its edges are not straight (occluded, damaged).
    """

    def __init__(self, dictionary: str, expected_ids: Iterable[int] | None = None,
                 min_side_px: float = 8.0, min_side_ratio: float = 0.2, min_cell_px: float = 2.0,
                 correct_dilation: bool = False, tone: str = "linear",
                 inner_edge: str = "level", dilation_per_tag: bool = False,
                 common_level: bool = False) -> None:
        self.dictionary_name = dictionary
        self.dictionary = get_dictionary(dictionary)
        n = dictionary_size(self.dictionary)
        ids = set(int(i) for i in expected_ids) if expected_ids else set(range(n))
        bad = sorted(i for i in ids if not 0 <= i < n)
        if bad:
            raise ConfigError(f"marker ids {bad} do not exist in {dictionary} (ids 0..{n - 1})",
                              "fix markers.marker_ids or the dictionary in scan.yaml")
        self.expected_ids = ids
        self.min_side_px = min_side_px
        self.min_side_ratio = min_side_ratio
        self.min_cell_px = min_cell_px
        self.correct_dilation = correct_dilation
        self.dilation_per_tag = dilation_per_tag
        self.common_level = common_level
        if inner_edge not in ("level", "centroid"):
            raise ConfigError(f"unknown inner-edge method {inner_edge!r}", "use 'level' or 'centroid'")
        self.inner_edge = inner_edge
        if tone not in ("linear", "srgb"):
            raise ConfigError(f"unknown image tone {tone!r}", "use 'linear' or 'srgb'")
        self.tone = tone
        self._cell_cache: dict[int, np.ndarray] = {}
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 4
        params.cornerRefinementMaxIterations = 60
        params.cornerRefinementMinAccuracy = 0.005
        # read each bit from the middle 40 % of its cell (OpenCV: 74 %): blurred bits
        # bleed into their neighbours' edges (markers of 9-16 px cells under a 2-3 px
        # blur: 5/15 -> 13/15 found)
        params.perspectiveRemoveIgnoredMarginPerCell = 0.3
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)

    def _cells(self, tag_id: int) -> np.ndarray:
        if tag_id not in self._cell_cache:
            n = self.dictionary.markerSize + 2
            img = cv2.aruco.generateImageMarker(self.dictionary, tag_id, n, borderBits=1)
            self._cell_cache[tag_id] = np.asarray(img < 128)
        return self._cell_cache[tag_id]

    def detect(self, image: np.ndarray, K: np.ndarray | None = None,
               dist: np.ndarray | None = None) -> DetectionResult:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        out = DetectionResult()
        if ids is None:
            return out
        found: dict[int, list[np.ndarray]] = {}
        deltas: dict[int, float] = {}
        edges = 255.0 * srgb.to_linear(gray) if self.tone == "srgb" else gray
        for c, i in zip(corners, ids.ravel(), strict=True):
            found.setdefault(int(i), []).append(np.asarray(c, np.float64).reshape(4, 2))
        for tag_id, quads in sorted(found.items()):
            if tag_id not in self.expected_ids:
                out.rejected.append({"id": tag_id, "reason": "id not expected on the base"})
                continue
            if len(quads) > 1:
                out.rejected.append({"id": tag_id, "reason": f"seen {len(quads)} times in one image"})
                continue
            reason = quad_problem(quads[0], self.min_side_px, self.min_side_ratio, self.min_cell_px,
                                  self.dictionary.markerSize + 2)
            if reason:
                out.rejected.append({"id": tag_id, "reason": reason})
                continue
            undistort = (K, dist) if K is not None and dist is not None and np.any(dist != 0) else None
            refined = refine_corners(edges, quads[0], self.dictionary.markerSize + 2, undistort=undistort,
                                     black=self._cells(tag_id) if self.correct_dilation else None,
                                     inner_edge=self.inner_edge, common_level=self.common_level)
            if refined is None:
                out.rejected.append({"id": tag_id, "reason": "edges not straight (occluded or damaged)"})
                continue
            q, sigma, delta = refined
            out.sigma[tag_id] = sigma
            out.tags[tag_id] = q
            if delta is not None:
                deltas[tag_id] = delta
        if len(deltas) >= 2 and out.tags:
            # one shift per image: the tone curve and blur are the image's, the toner the print's
            out.dilation_px = float(np.median(list(deltas.values())))
            if self.dilation_per_tag:
                # ... or each measured tag its own (blur and defocus vary across the image);
                # the others get the image's median
                out.tags = {i: remove_dilation({i: q}, deltas.get(i, out.dilation_px))[i]
                            for i, q in out.tags.items()}
            else:
                out.tags = remove_dilation(out.tags, out.dilation_px)
        return out


def remove_dilation(tags: FrameObservations, dilation_px: float) -> FrameObservations:
    """The tags' corners with every side moved inward by ``dilation_px`` (px)."""
    if not tags:
        return tags
    tag_ids = sorted(tags)
    stacked = np.stack([tags[i] for i in tag_ids])
    moved = stacked - dilation_px * _edge_offsets(stacked)
    return {i: moved[k] for k, i in enumerate(tag_ids)}


def undistort_points(pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel coordinates with the lens distortion removed (same K), iterated to 1e-9 px."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    out = cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), K, dist, R=None, P=K,
                              criteria=criteria)
    return np.asarray(out).reshape(-1, 2)


def refine_corners(gray: np.ndarray, quad: np.ndarray, cells: int, iterations: int = 3,
                   max_line_rms_px: float = 0.35,
                   undistort: tuple[np.ndarray, np.ndarray] | None = None,
                   black: np.ndarray | None = None, min_window_px: float = 1.25,
                   min_contrast: float = 5.0, inner_edge: str = "level", common_level: bool = False,
                   ) -> tuple[np.ndarray, float, float | None] | None:
    """Corners as intersections of straight lines fitted to the four outer edges.

    OpenCV's corner refinements pull the corners of a blurred black square inward by
    a few tenths of a pixel, which biases the scale by about one per cent for small
    markers. Here every side is sampled away from its corners; along each sample's
    normal (a window of +-0.45 border cells, at least +-``min_window_px``, at most 8 px)
    the edge sits where the profile crosses the mean of its black and white ends
    (unbiased for any symmetric blur; profiles with less than ``min_contrast`` grey
    levels between the ends stay put, except that a first search reaches 0.9 cells
    outward for them: blurred markers are detected up to half a cell inside their
    outline; with ``common_level`` each side is then located once more at one grey level,
    the median of its profiles' mid-levels). On `limbscan synth` frames against the projected ground truth
    this keeps the edges of 16-30 px markers within +0.007 px of the truth; the
    centroid of the gradient over the former +-0.5 px minimum window pulled markers
    under 20 px inward by 0.03 px (0.4 % of their size, the whole map's scale
    following). A total-least-squares line through those edge points per side and the
    intersections of neighbouring lines give the corners. ``cells`` is the number of
    modules across the marker (bits + 2 border cells). Returns the corners, their
    standard error (px) propagated from the scatter of the edge points about their
    lines (large for small, oblique, blurred markers) and, with the marker's cell grid
    ``black``, its :func:`border_dilation` (else None); or None when an edge is
    not straight (RMS distance of its edge points to their line above
    ``max_line_rms_px`` or 1.5 % of the side: an occluded or damaged marker) or cannot
    be measured. With ``undistort = (K, dist)`` the edge points are undistorted before
    the lines are fitted (edges are straight only in the undistorted image) and the
    corners are returned in undistorted pixel coordinates.
    """
    img = gray.astype(np.float32)
    quad = np.asarray(quad, np.float64)
    side = float(np.mean(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)))
    max_line_rms_px = max(max_line_rms_px, 0.015 * side)
    centre = quad.mean(axis=0)
    lines = []
    levels: list[float | None] = []
    fits: list[tuple[np.ndarray, np.ndarray, float, int, float]] = []
    distorted_lines: list[np.ndarray] = []
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if n @ (0.5 * (a + b) - centre) < 0:
            n = -n
        # the border cell's width across this side (foreshortened views squeeze it)
        extent = float(np.max((a - quad) @ n))
        cell_px = extent / cells
        half = float(np.clip(0.45 * cell_px, min_window_px, 8.0))
        step_px = 0.125 if half < 1.0 else 0.25
        offs = np.arange(-half, half + 1e-9, step_px)
        ts = np.linspace(0.2, 0.8, max(6, int(np.linalg.norm(b - a) / 1.5)))
        pts = a + ts[:, None] * (b - a)
        shift = np.zeros(len(pts))
        step, seen, _ = _outer_edge_step(img, pts, n, offs, shift, min_contrast)
        if not seen.all():
            # no edge in the window: on blurred markers the detector's quad can sit half a
            # border cell inside the outline; search outward over most of the white margin
            reach = float(np.clip(0.9 * cell_px, half, 8.0))
            found, _, _ = _outer_edge_step(img, pts, n, np.arange(-half, reach + 1e-9, step_px), shift,
                                           min_contrast)
            shift = np.where(seen, 0.0, found)
            step, _, _ = _outer_edge_step(img, pts, n, offs, shift, min_contrast)
        for it in range(iterations):
            if it:  # the first step is the one measured above
                step, _, _ = _outer_edge_step(img, pts, n, offs, shift, min_contrast)
            shift += np.clip(step, -1.0, 1.0)
        side_level = None
        if common_level:
            # one grey level for the whole side (the median of its profiles' mid-levels)
            # instead of each profile's own two-sample ends, which noise and, under blur,
            # the next edge 0.45 cells away pull about; the inner edges of its border
            # ('level') are located at the same level
            _, seen, mids = _outer_edge_step(img, pts, n, offs, shift, min_contrast)
            if seen.any():
                side_level = float(np.median(mids[seen]))
                for _ in range(iterations):
                    step, _, _ = _outer_edge_step(img, pts, n, offs, shift, min_contrast, side_level)
                    shift += np.clip(step, -1.0, 1.0)
        levels.append(side_level)
        good = np.abs(shift) < max(3.0, 0.75 * cell_px)
        if good.sum() < max(4, 0.6 * len(pts)):
            return None
        edge = pts[good] + shift[good, None] * n
        distorted_lines.append(_fit_line(edge))
        if undistort is not None:
            edge = undistort_points(edge, *undistort)
        mean = edge.mean(axis=0)
        _, sv, vt = np.linalg.svd(edge - mean)
        if sv[1] / np.sqrt(len(edge)) > max_line_rms_px:
            return None
        normal = vt[1]
        lines.append(np.array([normal[0], normal[1], -normal @ mean]))
        along = (edge - mean) @ vt[0]
        fits.append((mean, vt[0], max(float(sv[1]) / np.sqrt(max(len(edge) - 2, 1)), 0.02),
                     len(edge), float(along @ along)))
    out = np.empty((4, 2))
    var = np.empty(4)
    for k in range(4):
        p = np.cross(lines[k - 1], lines[k])  # corner k joins side k-1 and side k
        if abs(p[2]) < 1e-12:
            return None
        out[k] = p[:2] / p[2]
        v = 0.0
        for mean, direction, r, n_pts, spread in (fits[k - 1], fits[k]):
            d = float((out[k] - mean) @ direction)
            v += r * r * (1.0 / n_pts + d * d / max(spread, 1e-9))
        (ax, ay), (bx, by) = fits[k - 1][1], fits[k][1]
        sin = abs(float(ax * by - ay * bx))
        var[k] = v / max(sin * sin, 1e-3)
    ref = quad if undistort is None else undistort_points(quad, *undistort)
    if np.max(np.linalg.norm(out - ref, axis=1)) > max(3.0, 0.2 * side):
        return None
    delta = None
    if black is not None:
        out_d = np.array([_intersect(distorted_lines[k - 1], distorted_lines[k]) for k in range(4)])
        delta = border_dilation(img, out_d, black, iterations, inner_edge=inner_edge,
                                levels=levels if common_level else None)
    return out, float(np.sqrt(var.mean())), delta


def _outer_edge_step(img: np.ndarray, pts: np.ndarray, n: np.ndarray, window: np.ndarray,
                     shift: np.ndarray, min_contrast: float, level: float | None = None,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Along the outward normal ``n`` through ``pts + shift n``, where each profile over
    ``window`` (px) crosses the mean of its two ends (dark inside, light outside), and
    whether it has ``min_contrast`` between them (else its step is 0)."""
    base = pts + shift[:, None] * n
    samples = base[:, None, :] + window[None, :, None] * n  # (m, k, 2)
    prof = cv2.remap(img, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    dark, light = prof[:, :2].mean(axis=1), prof[:, -2:].mean(axis=1)
    mid = 0.5 * (dark + light)
    lv = mid if level is None else np.full(len(pts), level)
    rows = np.arange(len(pts))
    j = np.clip(np.argmax(prof >= lv[:, None], axis=1), 1, len(window) - 1)
    p0, p1 = prof[rows, j - 1], prof[rows, j]
    rise = p1 - p0
    frac = np.clip((lv - p0) / np.where(np.abs(rise) > 1e-6, rise, 1e-6), 0.0, 1.0)
    ok = light - dark > min_contrast
    return np.where(ok, window[j - 1] + frac * (window[j] - window[j - 1]), 0.0), ok, mid


def _fit_line(pts: np.ndarray) -> np.ndarray:
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean)
    return np.array([vt[1][0], vt[1][1], -vt[1] @ mean])


def _intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    p = np.cross(a, b)
    return np.asarray(p[:2] / (p[2] if abs(p[2]) > 1e-12 else 1e-12))


def _edge_offsets(uv: np.ndarray) -> np.ndarray:
    """Corner displacements (n, 4, 2) when every side of the quads ``uv`` (n, 4, 2) moves
    outward by one pixel: corner k solves n_{k-1} . d = 1 and n_k . d = 1."""
    e = np.roll(uv, -1, axis=1) - uv  # side k runs from corner k to k + 1
    n = np.stack([e[..., 1], -e[..., 0]], axis=-1)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    mid = 0.5 * (uv + np.roll(uv, -1, axis=1))
    n *= np.sign(np.sum((mid - uv.mean(axis=1, keepdims=True)) * n, axis=-1, keepdims=True))
    a, b = np.roll(n, 1, axis=1), n  # the sides meeting at corner k
    det = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    det = np.where(np.abs(det) < 1e-6, 1e-6, det)
    return np.stack([(b[..., 1] - a[..., 1]) / det, (a[..., 0] - b[..., 0]) / det], axis=-1)


def border_dilation(img: np.ndarray, quad: np.ndarray, black: np.ndarray, iterations: int = 3,
                    min_samples: int = 6, min_cell_px: float = 4.0,
                    min_contrast: float = 5.0, inner_edge: str = "level",
                    levels: Sequence[float | None] | None = None) -> float | None:
    """How far (px) the black of a marker reaches beyond its true outline.

    Blur followed by a non-linear tone curve (every camera), or toner spread on the
    print, moves every dark-to-light edge the same way: the black square looks larger
    and the scale follows. The black border's inner edge, where a white bit touches
    it, has the opposite polarity and moves the other way; comparing the measured
    border width with the width the outline predicts (through the homography of the
    outer corners ``quad``) gives the shift. ``inner_edge`` 'level' locates the inner
    edge as :func:`refine_corners` locates the outer ones (where the profile crosses the
    mean of its two ends), so both polarities are measured alike; 'centroid' takes the
    centroid of the profile's gradient (on 1080p `limbscan synth` frames, 45-60 px
    markers, it reads the dilation 0.013 px too small and the map comes out 0.09 % too
    large; on the `ci` renders' 20-28 px markers it happens to cancel the GPU's mipmap
    blur better than 'level', see the README). ``black`` is the marker's cell grid,
    border included. Sides whose border is under ``min_cell_px`` wide are skipped (a thin
    white bit is blurred by its neighbours); so are profiles with less than
    ``min_contrast`` grey levels between their ends (level) or no gradient (centroid).
    None when fewer than ``min_samples`` inner edge points exist.
    """
    c = black.shape[0]
    H = cv2.getPerspectiveTransform(np.array([[0, 0], [c, 0], [c, c], [0, c]], np.float32),
                                    quad.astype(np.float32)).astype(np.float64)
    centre = quad.mean(axis=0)
    deltas: list[np.ndarray] = []
    for k in range(4):
        cells = []
        for j in range(1, c - 1):
            if k == 0 and not black[1, j]:
                cells += [(j + f, 1.0) for f in (0.3, 0.5, 0.7)]
            elif k == 1 and not black[j, c - 2]:
                cells += [(c - 1.0, j + f) for f in (0.3, 0.5, 0.7)]
            elif k == 2 and not black[c - 2, j]:
                cells += [(j + f, c - 1.0) for f in (0.3, 0.5, 0.7)]
            elif k == 3 and not black[j, 1]:
                cells += [(1.0, j + f) for f in (0.3, 0.5, 0.7)]
        if not cells:
            continue
        a, b = quad[k], quad[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        if n @ (0.5 * (a + b) - centre) < 0:
            n = -n
        pred = cv2.perspectiveTransform(np.array(cells, np.float64).reshape(-1, 1, 2), H).reshape(-1, 2)
        width = (a - pred) @ n  # predicted border width at each point (px, positive)
        if np.median(width) < min_cell_px:
            continue  # a white bit this thin is blurred by its neighbours: no reliable edge
        half = float(np.clip(0.45 * np.median(width), 0.5, 8.0))
        offs = np.arange(-half, half + 1e-9, 0.125 if half < 1.0 else 0.25)
        rows = np.arange(len(pred))
        mid = 0.5 * (offs[1:] + offs[:-1])
        valid = np.ones(len(pred), bool)
        shift = np.zeros(len(pred))
        for _ in range(iterations):
            samples = (pred + shift[:, None] * n)[:, None, :] + offs[None, :, None] * n
            prof = cv2.remap(img, samples[..., 0].astype(np.float32), samples[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            if inner_edge == "level":
                # light bit (inside) -> dark border (outward): the edge is where the
                # profile crosses the mean of its two ends, as the outer edges are located
                light, dark = prof[:, :2].mean(axis=1), prof[:, -2:].mean(axis=1)
                level = 0.5 * (dark + light)
                if levels is not None and levels[k] is not None:
                    level = np.full(len(pred), levels[k])
                j = np.clip(np.argmax(prof <= level[:, None], axis=1), 1, len(offs) - 1)
                p0, p1 = prof[rows, j - 1], prof[rows, j]
                fall = p0 - p1
                frac = np.clip((p0 - level) / np.where(np.abs(fall) > 1e-6, fall, 1e-6), 0.0, 1.0)
                valid = light - dark > min_contrast
                step = np.where(valid, offs[j - 1] + frac * (offs[j] - offs[j - 1]), 0.0)
            else:  # centroid of the light-to-dark gradient
                grad = np.clip(-np.diff(prof, axis=1), 0.0, None)
                weight = grad.sum(axis=1)
                valid = weight > 1e-3
                step = np.where(valid, (grad * mid).sum(axis=1) / np.maximum(weight, 1e-9), 0.0)
            shift += np.clip(step, -1.0, 1.0)
        ok = valid & (np.abs(shift) < 0.5 * np.median(width))
        # measured width = predicted - shift (shift > 0 moves the inner edge outward)
        deltas.append((-shift[ok]) / (2.0 * (1.0 - 1.0 / c)))
    if not deltas:
        return None
    all_d = np.concatenate(deltas)
    if len(all_d) < min_samples:
        return None
    return float(np.median(all_d))


def quad_problem(quad: np.ndarray, min_side_px: float, min_side_ratio: float,
                 min_cell_px: float = 0.0, cells: int = 6) -> str:
    """Why a detected quad is not a trustworthy marker ('' when it is).

    A marker of ``cells`` modules across whose cells are thinner than ``min_cell_px``
    in some direction (small, or seen too obliquely) cannot have its edges measured.
    """
    if not np.all(np.isfinite(quad)):
        return "non-finite corners"
    sides = np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)
    if sides.min() < min_side_px:
        return f"too small ({sides.min():.1f} px side)"
    if sides.min() < min_side_ratio * sides.max():
        return f"too oblique (side ratio {sides.min() / sides.max():.2f})"
    if not cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2)):
        return "not convex"
    if min_cell_px > 0:
        widths = []
        for k in range(4):
            a, b = quad[k], quad[(k + 1) % 4]
            d = (b - a) / np.linalg.norm(b - a)
            widths.append(float(np.max(np.abs((quad - a) @ np.array([d[1], -d[0]])))))
        if min(widths) / cells < min_cell_px:
            return f"cells too thin ({min(widths) / cells:.1f} px)"
    return ""


# ---------------------------------------------------------------------------- poses
def pose_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).ravel()
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return pose_matrix(R.T, -R.T @ t)


def project(K: np.ndarray, T_cam: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixel coordinates of world points ``X`` (n, 3) in a camera ``T_cam``."""
    Xc = X @ T_cam[:3, :3].T + T_cam[:3, 3]
    z = Xc[:, 2:3]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = Xc[:, :2] / z
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def rms(residuals: np.ndarray) -> float:
    r = np.asarray(residuals).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if len(r) else 0.0


def tag_pose_candidates(corners: Corners, K: np.ndarray, size: float) -> list[tuple[np.ndarray, float]]:
    """The (up to two) IPPE-square poses of one tag in a camera, best first.

    Returns ``[(T_cam_tag, rms_px), ...]``; the second solution is the mirror
    ambiguity of a planar square, kept so that a map can resolve it.
    """
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        square_points(size), corners.reshape(4, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    out = []
    for k in range(int(n)):
        R, _ = cv2.Rodrigues(rvecs[k])
        T = pose_matrix(R, tvecs[k])
        if T[2, 3] <= 0:
            continue
        out.append((T, rms(project(K, T, square_points(size)) - corners)))
    out.sort(key=lambda p: p[1])
    return out


# ---------------------------------------------------------------------------- map
@dataclass
class MarkerMap:
    """Tag poses (tag -> map) and camera poses (map -> camera), in millimetres."""

    size_mm: float
    tags: dict[int, np.ndarray]
    cameras: dict[str, np.ndarray]

    def tag_corners(self, tag_id: int) -> np.ndarray:
        T = self.tags[tag_id]
        return square_points(self.size_mm) @ T[:3, :3].T + T[:3, 3]

    def tag_centre(self, tag_id: int) -> np.ndarray:
        return self.tags[tag_id][:3, 3].copy()

    def camera_centre(self, name: str) -> np.ndarray:
        T = self.cameras[name]
        return -T[:3, :3].T @ T[:3, 3]

    def transformed(self, T_new_old: np.ndarray) -> MarkerMap:
        """The same map expressed in another frame (a rigid transform new <- old)."""
        inv = invert(T_new_old)
        return MarkerMap(self.size_mm,
                         {i: T_new_old @ T for i, T in self.tags.items()},
                         {n: T @ inv for n, T in self.cameras.items()})


def tag_groups(observations: Mapping[str, FrameObservations]) -> list[list[int]]:
    """Groups of tags connected by being seen together in some image (largest first)."""
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for tags in observations.values():
        ids = list(tags)
        for i in ids:
            parent.setdefault(i, i)
        for i in ids[1:]:
            ra, rb = find(ids[0]), find(i)
            if ra != rb:
                parent[rb] = ra
    groups: dict[int, list[int]] = {}
    for i in parent:
        groups.setdefault(find(i), []).append(i)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: (-len(g), g[0]))


def _camera_from_map(tags_seen: FrameObservations, m: MarkerMap, K: np.ndarray,
                     single_tag_ratio: float = 3.0) -> np.ndarray | None:
    """Multi-tag PnP of one image against the tags already in the map.

    Candidates come from every known tag's two IPPE solutions; the one with the lowest
    reprojection error over all known corners seeds a Levenberg-Marquardt refinement.
    An image seeing a single mapped tag whose two IPPE solutions fit within a factor
    ``single_tag_ratio`` of each other is ambiguous and not registered (None).
    """
    known = [i for i in tags_seen if i in m.tags]
    if not known:
        return None
    if len(known) == 1:
        # one square: its two IPPE poses may fit equally well (the flip ambiguity)
        cands = tag_pose_candidates(tags_seen[known[0]], K, m.size_mm)
        if len(cands) == 2 and cands[1][1] < single_tag_ratio * max(cands[0][1], 0.05):
            return None
    obj = np.concatenate([m.tag_corners(i) for i in known])
    img = np.concatenate([tags_seen[i] for i in known])
    best: tuple[float, np.ndarray] | None = None
    for i in known:
        for T_cam_tag, _ in tag_pose_candidates(tags_seen[i], K, m.size_mm):
            T = T_cam_tag @ invert(m.tags[i])
            e = rms(project(K, T, obj) - img)
            if best is None or e < best[0]:
                best = (e, T)
    if best is None:
        return None
    T = best[1]
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    rvec, tvec = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, None,
                                      rvec.copy(), T[:3, 3].reshape(3, 1).copy())
    T_ref = pose_matrix(cv2.Rodrigues(rvec)[0], tvec)
    if rms(project(K, T_ref, obj) - img) <= best[0]:
        return T_ref
    return T


def _mean_normal(m: MarkerMap) -> np.ndarray:
    n = np.sum([T[:3, 2] for T in m.tags.values()], axis=0)
    return np.asarray(n / max(np.linalg.norm(n), 1e-12))


def _add_tag(tag_id: int, corners: Corners, T_cam_map: np.ndarray, m: MarkerMap, K: np.ndarray,
             ambiguity_ratio: float = 2.0) -> None:
    """Place a new tag in the map from one image whose camera pose is known.

    IPPE's two solutions are resolved by reprojection error; when they are about as
    good (ratio under ``ambiguity_ratio``), by agreement with the normals of the map.
    """
    cands = [(invert(T_cam_map) @ T, e) for T, e in tag_pose_candidates(corners, K, m.size_mm)]
    if not cands:
        return
    choice = cands[0][0]
    if len(cands) == 2 and m.tags and cands[1][1] < ambiguity_ratio * max(cands[0][1], 1e-3):
        normal = _mean_normal(m)
        choice = max(cands, key=lambda c: float(c[0][:3, 2] @ normal))[0]
    m.tags[tag_id] = choice


def build_map(observations: Mapping[str, FrameObservations], K: np.ndarray, size_mm: float,
              ) -> MarkerMap:
    """Incremental initial map: start from the image seeing most tags, then keep adding
    the image that sees most tags already in the map (registering it by multi-tag PnP
    and placing the new tags it sees). Images that cannot be registered are left out.
    """
    frames = {n: t for n, t in observations.items() if t}
    m = MarkerMap(size_mm, {}, {})
    if not frames:
        return m
    seed = max(frames, key=lambda n: (len(frames[n]), -sorted(frames).index(n)))
    seen = frames[seed]
    # reference tag: the least ambiguous one (largest ratio between its two IPPE errors)
    def ambiguity(i: int) -> float:
        c = tag_pose_candidates(seen[i], K, size_mm)
        return c[1][1] / max(c[0][1], 1e-6) if len(c) > 1 else 1e6
    ref = max(seen, key=ambiguity)
    cands = tag_pose_candidates(seen[ref], K, size_mm)
    m.tags[ref] = np.eye(4)
    m.cameras[seed] = cands[0][0]
    for i, c in seen.items():
        if i != ref:
            _add_tag(i, c, m.cameras[seed], m, K)
    refined = _camera_from_map(seen, m, K)
    if refined is not None:
        m.cameras[seed] = refined
    remaining = set(frames) - {seed}
    deferred: dict[str, int] = {}  # image -> mapped tags it saw when it could not be registered

    def overlap(n: str) -> tuple[int, int, str]:
        return (sum(1 for i in frames[n] if i in m.tags), len(frames[n]), n)

    while remaining:
        # images that failed are retried only once the map shows them more tags
        ready = [n for n in remaining if n not in deferred or overlap(n)[0] > deferred[n]]
        if not ready:
            break
        nxt = max(ready, key=overlap)
        if overlap(nxt)[0] == 0:
            break
        T = _camera_from_map(frames[nxt], m, K)
        if T is None:
            deferred[nxt] = overlap(nxt)[0]
            continue
        remaining.discard(nxt)
        m.cameras[nxt] = T
        for i, c in frames[nxt].items():
            if i not in m.tags:
                _add_tag(i, c, T, m, K)
    return m


# ---------------------------------------------------------------------------- optimisation
@dataclass
class Residuals:
    """Reprojection residuals (px) per (image, tag) observation, after optimisation."""

    per_observation: dict[tuple[str, int], np.ndarray]

    def frame_rms(self, name: str) -> float:
        r = [v for (n, _), v in self.per_observation.items() if n == name]
        return rms(np.concatenate(r)) if r else 0.0

    def tag_rms(self, tag_id: int) -> float:
        r = [v for (_, i), v in self.per_observation.items() if i == tag_id]
        return rms(np.concatenate(r)) if r else 0.0

    def overall_rms(self) -> float:
        return rms(np.concatenate(list(self.per_observation.values()))) if self.per_observation else 0.0


def optimise_map(m: MarkerMap, observations: Mapping[str, FrameObservations], K: np.ndarray,
                 loss: str = "huber", loss_scale_px: float = 1.0, max_nfev: int = 200,
                 sigmas: Mapping[str, Mapping[int, float]] | None = None,
                 ) -> tuple[MarkerMap, Residuals]:
    """Jointly refine every tag pose and every camera pose of ``m``.

    Minimises the corner reprojection error of all observations of mapped tags in
    mapped images with ``scipy.optimize.least_squares`` (trust-region reflective, a
    sparse Jacobian pattern, a robust ``loss`` of scale ``loss_scale_px``). The first
    tag of the map stays fixed (it fixes the gauge; the scale comes from the tag side).
    With ``sigmas`` (standard errors of the corners per image and tag, px) every
    observation is weighted by the inverse of its error relative to the median error,
    so precise (large, sharp, frontal) markers count more; residuals are reported in px.
    """
    cams = sorted(m.cameras)
    ref = next(iter(m.tags))
    free_tags = sorted(i for i in m.tags if i != ref)
    cam_index = {n: k for k, n in enumerate(cams)}
    tag_index = {i: k for k, i in enumerate(free_tags)}
    obs = [(n, i, c) for n in cams for i, c in sorted(observations[n].items()) if i in m.tags]
    if not obs:
        return m, Residuals({})
    o_cam = np.array([cam_index[n] for n, _, _ in obs])
    o_tag = np.array([tag_index.get(i, -1) for _, i, _ in obs])
    o_uv = np.stack([c for _, _, c in obs])  # (n_obs, 4, 2)
    if sigmas:
        s_o = np.array([sigmas.get(n, {}).get(i, np.nan) for n, i, _ in obs])
        s_o = np.where(np.isfinite(s_o), s_o, np.nanmedian(s_o) if np.isfinite(s_o).any() else 1.0)
        s_o = np.maximum(s_o, 0.03)
        o_w = (np.median(s_o) / s_o)[:, None, None]
    else:
        o_w = np.ones((len(obs), 1, 1))
    sq = square_points(m.size_mm)
    nc, nt = len(cams), len(free_tags)

    def pack() -> np.ndarray:
        x = np.zeros(6 * (nc + nt))
        for k, n in enumerate(cams):
            x[6 * k:6 * k + 3] = Rotation.from_matrix(m.cameras[n][:3, :3]).as_rotvec()
            x[6 * k + 3:6 * k + 6] = m.cameras[n][:3, 3]
        for k, i in enumerate(free_tags):
            j = 6 * (nc + k)
            x[j:j + 3] = Rotation.from_matrix(m.tags[i][:3, :3]).as_rotvec()
            x[j + 3:j + 6] = m.tags[i][:3, 3]
        return x

    T_ref = m.tags[ref]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c = x[:6 * nc].reshape(nc, 6)
        t = x[6 * nc:].reshape(nt, 6)
        Rc = Rotation.from_rotvec(c[:, :3]).as_matrix()
        Rt = Rotation.from_rotvec(t[:, :3]).as_matrix() if nt else np.zeros((0, 3, 3))
        Rt = np.concatenate([Rt, T_ref[None, :3, :3]])  # index -1 -> reference tag
        tt = np.concatenate([t[:, 3:], T_ref[None, :3, 3]])
        return Rc, c[:, 3:], Rt, tt

    def residuals(x: np.ndarray, weighted: bool = True) -> np.ndarray:
        Rc, tc, Rt, tt = unpack(x)
        Xw = np.einsum("oij,kj->oki", Rt[o_tag], sq) + tt[o_tag][:, None, :]
        Xc = np.einsum("oij,okj->oki", Rc[o_cam], Xw) + tc[o_cam][:, None, :]
        z = np.maximum(Xc[..., 2], 1e-6)
        u = K[0, 0] * Xc[..., 0] / z + K[0, 2]
        v = K[1, 1] * Xc[..., 1] / z + K[1, 2]
        r = np.stack([u, v], axis=-1) - o_uv
        return (r * o_w if weighted else r).ravel()

    sparsity = lil_matrix((8 * len(obs), 6 * (nc + nt)), dtype=np.int8)
    for k in range(len(obs)):
        rows = slice(8 * k, 8 * k + 8)
        sparsity[rows, 6 * o_cam[k]:6 * o_cam[k] + 6] = 1
        if o_tag[k] >= 0:
            j = 6 * (nc + o_tag[k])
            sparsity[rows, j:j + 6] = 1
    # tight LSMR tolerances: with the defaults the inexact trust-region steps need
    # hundreds of iterations on maps of ~30 tags and ~40 images. ftol 1e-6: the map is
    # final within ~30 evaluations; the trust region then creeps (200 evaluations, cost
    # -0.006 %, corners moved < 0.001 mm on a 32-tag, 130-image `ci` map)
    result = least_squares(residuals, pack(), jac="2-point", jac_sparsity=sparsity.tocsr(),
                           loss=loss, f_scale=loss_scale_px, x_scale="jac", method="trf",
                           tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12},
                           max_nfev=max_nfev, xtol=1e-10, ftol=1e-6)
    log.debug("marker map optimisation: %s, cost %.4g -> %.4g, %d evaluations",
              result.message, 0.5 * np.sum(residuals(pack()) ** 2), result.cost, result.nfev)
    Rc, tc, Rt, tt = unpack(result.x)
    new = MarkerMap(m.size_mm,
                    {ref: T_ref.copy(), **{i: pose_matrix(Rt[k], tt[k]) for i, k in tag_index.items()}},
                    {n: pose_matrix(Rc[k], tc[k]) for n, k in cam_index.items()})
    r = residuals(result.x, weighted=False).reshape(len(obs), 4, 2)
    return new, Residuals({(n, i): r[k] for k, (n, i, _) in enumerate(obs)})


# ---------------------------------------------------------------------------- marker frame
def marker_frame(m: MarkerMap) -> np.ndarray:
    """The rigid transform (marker frame <- map frame) of the project's world frame.

    The markers' plane (least-squares plane through the tag centres; the mean tag
    normal for fewer than three tags or collinear tags) is z = 0, z points to the side
    the cameras are on, the origin is the centroid of the tag centres and x points
    toward the centre of the lowest-id tag, projected into the plane.
    """
    ids = sorted(m.tags)
    centres = np.stack([m.tag_centre(i) for i in ids])
    origin = centres.mean(axis=0)
    normal = _mean_normal(m)
    if len(ids) >= 3:
        _, s, vt = np.linalg.svd(centres - origin)
        if s[1] > 1e-3 * max(s[0], 1e-12):
            normal = vt[2]
    elif len(ids) == 2:
        d = centres[1] - centres[0]
        d /= np.linalg.norm(d)
        normal = normal - (normal @ d) * d
        normal /= np.linalg.norm(normal)
    if m.cameras:
        heights = [(m.camera_centre(n) - origin) @ normal for n in m.cameras]
        if np.median(heights) < 0:
            normal = -normal
    elif normal @ _mean_normal(m) < 0:
        normal = -normal
    x = m.tag_centre(ids[0]) - origin
    x -= (x @ normal) * normal
    if np.linalg.norm(x) < 1e-9:  # one tag at the origin: use its own x axis
        x = m.tags[ids[0]][:3, 0] - (m.tags[ids[0]][:3, 0] @ normal) * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    R = np.stack([x, y, normal])
    return pose_matrix(R, -R @ origin)


# ---------------------------------------------------------------------------- diagnostics
def triangulate(K: np.ndarray, poses: Sequence[np.ndarray], uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen at ``uv`` (n, 2) by cameras ``poses``."""
    rows = []
    for T, (u, v) in zip(poses, uv, strict=True):
        P = K @ T[:3, :]
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.asarray(rows))
    X = vt[-1]
    return np.asarray(X[:3] / X[3])


def free_side_lengths(m: MarkerMap, observations: Mapping[str, FrameObservations], K: np.ndarray,
                      ) -> dict[int, float]:
    """Mean side length (mm) of every tag whose corners are triangulated freely from the
    optimised cameras (no square constraint): a check of the scale's consistency."""
    out: dict[int, float] = {}
    for i in sorted(m.tags):
        views = [(m.cameras[n], observations[n][i]) for n in m.cameras if i in observations[n]]
        if len(views) < 2:
            continue
        P = np.stack([triangulate(K, [v[0] for v in views], np.stack([v[1][k] for v in views]))
                      for k in range(4)])
        out[i] = float(np.mean(np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)))
    return out


def _fit_square(P: np.ndarray, size_mm: float) -> np.ndarray:
    """Pose (4x4, tag -> map) of the square of side ``size_mm`` nearest the 4 points
    ``P`` (rigid Kabsch fit, no scale)."""
    Q = square_points(size_mm)
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((Q - cq).T @ (P - cp))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    R = Vt.T @ D @ U.T
    return pose_matrix(R, cp - R @ cq)


def _tag_error(T_tag: np.ndarray, views: Sequence[tuple[np.ndarray, np.ndarray]], K: np.ndarray,
               size_mm: float) -> float:
    """Reprojection RMS (px) of a tag at pose ``T_tag`` in the (camera pose, corners) views."""
    obj = (T_tag @ np.c_[square_points(size_mm), np.ones(4)].T).T[:, :3]
    return rms(np.concatenate([project(K, Tc, obj) - uv for Tc, uv in views]))


def retriangulate_tags(m: MarkerMap, observations: Mapping[str, FrameObservations],
                       K: np.ndarray, passes: int = 2) -> int:
    """Re-place every tag from all the registered images that see it.

    :func:`build_map` places a tag from the first image that shows it, so a small or
    oblique tag can start millimetres off (its single-view pose is poorly determined
    along the viewing ray), far enough for the robust bundle adjustment to treat its
    good observations as outliers. Here its corners are triangulated (DLT) from every
    registered image, a square of the known side is fitted to them, and that pose
    replaces the first one when it reprojects better; the images are then re-registered
    on the new map. Returns the number of tags moved."""
    moved: set[int] = set()
    for _ in range(passes):
        changed = 0
        for tag_id in list(m.tags):
            views = [(m.cameras[n], t[tag_id]) for n, t in observations.items()
                     if n in m.cameras and tag_id in t]
            if len(views) < 2:
                continue
            P = np.stack([triangulate(K, [v[0] for v in views], np.stack([v[1][k] for v in views]))
                          for k in range(4)])
            if not np.all(np.isfinite(P)):
                continue
            T_new = _fit_square(P, m.size_mm)

            if _tag_error(T_new, views, K, m.size_mm) < _tag_error(m.tags[tag_id], views, K, m.size_mm):
                m.tags[tag_id] = T_new
                moved.add(tag_id)
                changed += 1
        for n, t in observations.items():
            if n in m.cameras:
                T = _camera_from_map(t, m, K)
                if T is not None:
                    m.cameras[n] = T
        if not changed:
            break
    return len(moved)


# ---------------------------------------------------------------------------- whole solve
@dataclass
class MapSolution:
    """A marker map in the marker frame with its residuals and what was left out."""

    map: MarkerMap
    residuals: Residuals
    rejected_frames: dict[str, str]
    dropped_observations: list[tuple[str, int, float]]
    dropped_tags: dict[int, str]


def solve_map(observations: Mapping[str, FrameObservations], K: np.ndarray, size_mm: float,
              loss: str = "huber", loss_scale_px: float = 1.0, max_observation_rms_px: float = 2.0,
              max_frame_rms_px: float = 3.0, min_tag_frames: int = 2,
              sigmas: Mapping[str, Mapping[int, float]] | None = None) -> MapSolution:
    """Build, optimise and clean a marker map, expressed in the marker frame.

    Tags seen in fewer than ``min_tag_frames`` images are left out; after a first joint
    optimisation, single observations with a reprojection RMS above
    ``max_observation_rms_px`` (misdetections) are dropped, then images above
    ``max_frame_rms_px``; the map is re-optimised after each removal.
    """
    counts: dict[int, int] = {}
    for tags in observations.values():
        for i in tags:
            counts[i] = counts.get(i, 0) + 1
    dropped_tags = {i: f"seen in {c} image(s) only" for i, c in counts.items() if c < min_tag_frames}
    obs = {n: {i: c for i, c in t.items() if i not in dropped_tags} for n, t in observations.items()}
    rejected: dict[str, str] = {n: "no usable markers" for n, t in obs.items() if not t}
    obs = {n: t for n, t in obs.items() if t}
    m = build_map(obs, K, size_mm)
    retriangulate_tags(m, obs, K)
    for n in obs:
        if n not in m.cameras:
            rejected[n] = "could not be registered to the map"
    m, res = optimise_map(m, obs, K, loss, loss_scale_px, sigmas=sigmas)
    dropped: list[tuple[str, int, float]] = []
    bad = [(n, i, rms(r)) for (n, i), r in res.per_observation.items() if rms(r) > max_observation_rms_px]
    if bad:
        for n, i, e in bad:
            dropped.append((n, i, e))
            del obs[n][i]
        for n in [n for n in m.cameras if not any(i in m.tags for i in obs[n])]:
            rejected[n] = "all its markers were outliers"
            del m.cameras[n]
        m, res = optimise_map(m, obs, K, loss, loss_scale_px, sigmas=sigmas)
    for _ in range(3):
        worst = {n: res.frame_rms(n) for n in m.cameras}
        too_high = [n for n, e in worst.items() if e > max_frame_rms_px]
        if not too_high:
            break
        for n in too_high:
            rejected[n] = f"reprojection RMS {worst[n]:.2f} px > {max_frame_rms_px} px"
            del m.cameras[n]
        if not m.cameras:
            break
        m, res = optimise_map(m, obs, K, loss, loss_scale_px, sigmas=sigmas)
    if m.tags and m.cameras:
        m = m.transformed(marker_frame(m))
    return MapSolution(m, res, rejected, dropped, dropped_tags)
