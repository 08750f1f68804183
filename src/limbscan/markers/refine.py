"""Sub-pixel marker corners from straight lines fitted to the outer edges, and the
outline dilation (how far the black reaches beyond the true outline) and its removal."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from limbscan.markers.geometry import FrameObservations, distort_points, undistort_points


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
    blur better than 'level', see docs/stages/markers.md). ``black`` is the marker's cell grid,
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


def remove_dilation(tags: FrameObservations, dilation_px: float,
                    undistort: tuple[np.ndarray, np.ndarray] | None = None) -> FrameObservations:
    """The tags' corners with every side moved inward by ``dilation_px`` (px).

    The dilation is measured in the image as the camera recorded it; with ``undistort =
    (K, dist)`` the (undistorted) corners are taken back into that image, moved there and
    undistorted again, so the shift follows the lens's local magnification (barrel
    distortion squeezes the image's edges: a shift of 0.3 px there is more after
    undistortion)."""
    if not tags:
        return tags
    tag_ids = sorted(tags)
    stacked = np.stack([tags[i] for i in tag_ids])
    if undistort is None:
        moved = stacked - dilation_px * _edge_offsets(stacked)
    else:
        K, dist = undistort
        seen = distort_points(stacked.reshape(-1, 2), K, dist).reshape(stacked.shape)
        moved_seen = seen - dilation_px * _edge_offsets(seen)
        moved = undistort_points(moved_seen.reshape(-1, 2), K, dist).reshape(stacked.shape)
    return {i: moved[k] for k, i in enumerate(tag_ids)}
