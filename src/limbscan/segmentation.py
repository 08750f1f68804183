"""Foreground segmentation of the limb and its marker base.

Three parts:

* :class:`OnnxSegmenter`: any salient-object ONNX model with a ``1x3xHxW`` RGB input
  (ImageNet mean/std on [0, 1]) and a ``1x1xHxW`` (or ``1xHxW``) output 0, such as
  U²-Netp; the output is min-max normalised and thresholded.
* :func:`marker_prior`: from the ArUco markers detected in a frame (each posed with
  IPPE on its known size), the outline of the base in the image, the projected prism
  over it up to ``max_height_mm`` (nothing of the object lies outside it) and a seed
  column above the base centre.
* :func:`segment_frame`: model (or GrabCut with no weights) inside the prism, the
  connected component(s) standing on the base, holes filled.

Models are looked up in :func:`models_dir` (``$LIMBSCAN_MODELS``, default
``<repo>/models``), filled by ``scripts/fetch_models.sh``; nothing is downloaded here.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import MasksConfig
from limbscan.errors import InputError, MissingToolError

log = logging.getLogger(__name__)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def models_dir() -> Path:
    """Folder of the segmentation weights: ``$LIMBSCAN_MODELS`` or ``<repo>/models``."""
    env = os.environ.get("LIMBSCAN_MODELS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "models"


def model_path(name: str) -> Path:
    """Resolve ``masks.model``: a name in :func:`models_dir` or a path to an .onnx file."""
    p = Path(name).expanduser()
    if p.suffix.lower() == ".onnx" or p.is_absolute() or len(p.parts) > 1:
        path = p
    else:
        path = models_dir() / f"{name}.onnx"
    if not path.is_file():
        raise MissingToolError(
            f"segmentation model {path} is missing",
            "run scripts/fetch_models.sh (or set LIMBSCAN_MODELS to the folder holding it, "
            "or masks.backend: grabcut to segment without weights)")
    return path


# --------------------------------------------------------------------------- ONNX


class OnnxSegmenter:
    """A salient-object ONNX model: ``probability(image_bgr) -> float32 HxW in [0, 1]``."""

    def __init__(self, path: Path, input_size: int = 320, threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise InputError(f"segmentation model {self.path} cannot be loaded "
                             f"({' '.join(str(exc).split())[:160]})",
                             "use an ONNX file (opset >= 11) or re-run scripts/fetch_models.sh"
                             ) from exc
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise InputError(f"segmentation model {self.path} has {len(inputs)} inputs, "
                             "expected one 1x3xHxW image",
                             "export the model with a single image input")
        shape = list(inputs[0].shape)
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise InputError(f"segmentation model {self.path} takes input of shape {shape}, "
                             "expected 1x3xHxW (RGB)",
                             "export the model with an NCHW RGB input")
        self.input_name = inputs[0].name
        h = shape[2] if isinstance(shape[2], int) and shape[2] > 0 else input_size
        w = shape[3] if isinstance(shape[3], int) and shape[3] > 0 else input_size
        if (h, w) != (input_size, input_size) and isinstance(shape[2], int):
            log.debug("model %s has a fixed %dx%d input (masks.input_size=%d ignored)",
                      self.path.name, w, h, input_size)
        self.size = (int(w), int(h))
        out_shape = list(self.session.get_outputs()[0].shape)
        if len(out_shape) not in (3, 4):
            raise InputError(f"segmentation model {self.path} gives output 0 of shape "
                             f"{out_shape}, expected 1x1xHxW", "use a salient-object model")

    def preprocess(self, image_bgr: np.ndarray) -> np.ndarray:
        rgb = cv2.cvtColor(cv2.resize(image_bgr, self.size, interpolation=cv2.INTER_AREA),
                           cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        x = (rgb - IMAGENET_MEAN) / IMAGENET_STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def probability(self, image_bgr: np.ndarray) -> np.ndarray:
        """Min-max normalised output 0, resized to the image (float32 in [0, 1])."""
        out = self.session.run(None, {self.input_name: self.preprocess(image_bgr)})[0]
        pred = np.asarray(out, np.float32).reshape(out.shape[-2], out.shape[-1])
        lo, hi = float(pred.min()), float(pred.max())
        pred = (pred - lo) / (hi - lo) if hi > lo else np.zeros_like(pred)
        h, w = image_bgr.shape[:2]
        return cv2.resize(pred, (w, h), interpolation=cv2.INTER_LINEAR)


# --------------------------------------------------------------------------- markers


@dataclass
class MarkerPrior:
    """What the markers of one frame say about where the object is (image pixels)."""

    n_markers: int
    base: np.ndarray
    """Convex outline of all marker corners (Nx2 int32), on the base: always object."""
    quads: list[np.ndarray] = field(default_factory=list)
    """Marker quads (4x2 int32)."""
    roi: np.ndarray | None = None
    """Convex outline of the prism over the (widened) base up to max_height_mm."""
    column: np.ndarray | None = None
    """Outline of a thin column above the base centre (probably the limb)."""
    bounds: list[np.ndarray] = field(default_factory=list)
    """Convex outlines whose union bounds the object tighter than ``roi``: the base slab
    (the prism's foot, about the marker plane) and the limb's cylinder (within the
    outermost marker ring, up to max_height_mm)."""
    foot_radius: float = 0.0
    """Radius (mm) of the prism's foot around the base centre."""
    plane: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """``(K, origin, basis)``: the base frame in the camera frame (mm), origin at the base
    centre, basis columns u, v (in the plane) and up (toward the camera side)."""

    def plane_homography(self, z_mm: float) -> np.ndarray | None:
        """Homography from base-frame ``(u, v)`` (mm) at height ``z_mm`` to pixels (pinhole,
        the lens distortion left out)."""
        if self.plane is None:
            return None
        K, origin, basis = self.plane
        return np.asarray(K @ np.column_stack([basis[:, 0], basis[:, 1],
                                               origin + z_mm * basis[:, 2]]))


def aruco_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    if not hasattr(cv2.aruco, dictionary):
        raise InputError(f"unknown ArUco dictionary '{dictionary}' in scan.yaml markers",
                         "use an OpenCV name such as DICT_4X4_50")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(d, params)


def detect_markers(detector: cv2.aruco.ArucoDetector, image_bgr: np.ndarray
                   ) -> tuple[list[np.ndarray], list[int]]:
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return [], []
    return [c.reshape(4, 2).astype(np.float64) for c in corners], [int(i) for i in ids.ravel()]


def marker_prior(corners: list[np.ndarray], K: np.ndarray, dist: np.ndarray, size_mm: float,
                 max_height_mm: float, margin: float, base_thickness_mm: float = 0.0,
                 retries: int = 2) -> MarkerPrior | None:
    """The base outline, the object's prism, its tighter bounds and a seed column from a
    frame's markers (``base_thickness_mm``: depth of the base under the marker plane).

    When no plane or no ring fits, a false detection (e.g. on the background) may be to
    blame: up to ``retries`` times, each of the three markers farthest from the others is
    left out in turn, and the first prior with a fitted plane and ring is returned."""
    prior = _marker_prior(corners, K, dist, size_mm, max_height_mm, margin, base_thickness_mm)
    if prior is None or prior.plane is not None or retries <= 0 or len(corners) <= 4:
        return prior
    centres = np.array([c.mean(axis=0) for c in corners])
    far = np.argsort(-np.linalg.norm(centres - np.median(centres, axis=0), axis=1))
    for k in far[:3]:
        rest = [c for i, c in enumerate(corners) if i != k]
        other = marker_prior(rest, K, dist, size_mm, max_height_mm, margin, base_thickness_mm,
                             retries - 1)
        if other is not None and other.plane is not None:
            log.debug("marker %d of %d is off the rings: left out", k, len(corners))
            return other
    return prior


def map_prior(corners_mm: Sequence[np.ndarray], R: np.ndarray, t: np.ndarray, K: np.ndarray,
              dist: np.ndarray, size_mm: float, max_height_mm: float, margin: float,
              base_thickness_mm: float = 0.0) -> MarkerPrior | None:
    """The prior from the marker map (stage C): every marker of the base, seen or not,
    projected with the frame's pose (``x_cam = R X + t``, mm). A frame that shows two
    markers low down gets the same bounds as one that shows the whole ring."""
    corners = []
    for c in corners_mm:
        X = np.asarray(c, np.float64).reshape(4, 3) @ np.asarray(R).T + np.asarray(t)
        if np.all(X[:, 2] > 1.0):  # in front of the camera
            corners.append(_project(X, K, dist))
    return marker_prior(corners, K, dist, size_mm, max_height_mm, margin, base_thickness_mm,
                        retries=0)


def _marker_prior(corners: list[np.ndarray], K: np.ndarray, dist: np.ndarray, size_mm: float,
                  max_height_mm: float, margin: float, base_thickness_mm: float
                  ) -> MarkerPrior | None:
    if not corners:
        return None
    pts = np.concatenate(corners)
    base = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
    prior = MarkerPrior(len(corners), np.round(base).astype(np.int32),
                        [np.round(c).astype(np.int32) for c in corners])
    half = size_mm / 2.0
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]],
                   np.float64)
    normals, centres = [], []
    for c in corners:
        ok, rvec, tvec = cv2.solvePnP(obj, c, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            continue
        R, _ = cv2.Rodrigues(rvec)
        n = R[:, 2]
        t = tvec.ravel()
        if float(n @ t) > 0:  # the marker's z must face the camera
            n = -n
        normals.append(n)
        centres.append(t)
    if not normals:
        return prior
    n = np.median(np.asarray(normals), axis=0)
    n /= np.linalg.norm(n)
    p0 = np.median(np.asarray(centres), axis=0)
    # Back-project every marker corner onto the base plane (camera frame, mm); the plane
    # is refined so that every marker comes out as a square of its printed size.
    und = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    rays = np.column_stack([und, np.ones(len(und))])
    plane = fit_marker_plane(rays, n, float(p0 @ n), size_mm)
    if plane is None:
        log.debug("marker plane fit failed (%d markers)", len(corners))
        return prior
    n, dist_plane = plane
    P = rays * (dist_plane / (rays @ n))[:, None]
    up = n if float(n @ -P.mean(axis=0)) > 0 else -n  # toward the camera side of the plane
    basis = _plane_basis(up)
    origin = P.mean(axis=0)
    q = (P - origin) @ basis[:, :2]
    q_centres = q.reshape(-1, 4, 2).mean(axis=1)
    # The markers surround the object: its centre is the centre of the ring(s) they lie
    # on, found even from the part of the rings a view shows.
    c2 = ring_centre(q_centres)
    if c2 is None:
        log.debug("no ring centre from %d markers", len(corners))
        return prior
    centre = origin + basis[:, :2] @ c2
    prior.plane = (np.asarray(K, np.float64), centre, basis)
    d_corners = np.linalg.norm(q - c2, axis=1)
    d_centres = np.linalg.norm(q_centres - c2, axis=1)
    r_foot = (1.0 + margin) * float(d_corners.max())
    prior.foot_radius = r_foot
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.column_stack([np.cos(angles), np.sin(angles)]) @ basis[:, :2].T
    foot = centre + r_foot * ring
    top = foot + up * max_height_mm
    prism = np.concatenate([foot, top])
    r_col = 0.15 * float(d_centres.min())
    column = np.concatenate([centre + r_col * ring[::3] + up * z
                             for z in (2.0, 0.12 * max_height_mm)])
    ok_prism = prism[:, 2] > 1.0
    if not np.all(ok_prism):
        prism = _clip_front(foot, top)
    img_prism = _project(prism, K, dist)
    prior.roi = np.round(cv2.convexHull(img_prism.astype(np.float32)).reshape(-1, 2)).astype(
        np.int32)
    # Tighter: the object is the limb, standing within the outermost marker ring, and the
    # base (a slab about the marker plane, as wide as the prism's foot).
    r_limb = float(d_corners.max())
    z_lo, z_hi = -(base_thickness_mm + 10.0), 10.0
    hulls = []
    for r, za, zb in ((r_foot, z_lo, z_hi), (r_limb, 0.0, max_height_mm)):
        a, b = centre + r * ring + up * za, centre + r * ring + up * zb
        pr = np.concatenate([a, b])
        if not np.all(pr[:, 2] > 1.0):
            pr = _clip_front(a, b)
        hulls.append(np.round(cv2.convexHull(_project(pr, K, dist).astype(np.float32))
                              .reshape(-1, 2)).astype(np.int32))
    prior.bounds = hulls
    if np.all(column[:, 2] > 1.0):
        col = _project(column, K, dist)
        prior.column = np.round(cv2.convexHull(col.astype(np.float32)).reshape(-1, 2)).astype(
            np.int32)
    return prior


def _plane_points(params: np.ndarray, rays: np.ndarray) -> np.ndarray | None:
    theta, phi, d = params
    n = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    denom = rays @ n
    if np.any(np.abs(denom) < 1e-9):
        return None
    return rays * (d / denom)[:, None]


def fit_marker_plane(rays: np.ndarray, n0: np.ndarray, d0: float, size_mm: float
                     ) -> tuple[np.ndarray, float] | None:
    """Plane ``n.X = d`` (camera frame) on which the markers' corner rays (4 per marker)
    give squares of side ``size_mm``; starts from ``(n0, d0)``."""
    from scipy.optimize import least_squares

    if d0 < 0:
        n0, d0 = -n0, -d0
    theta0 = float(np.arccos(np.clip(n0[2], -1.0, 1.0)))
    phi0 = float(np.arctan2(n0[1], n0[0]))
    diag = size_mm * np.sqrt(2.0)

    def residuals(params: np.ndarray) -> np.ndarray:
        P = _plane_points(params, rays)
        if P is None:
            return np.full(len(rays) // 4 * 6, 1e3)
        Q = P.reshape(-1, 4, 3)
        sides = np.linalg.norm(Q - np.roll(Q, -1, axis=1), axis=2) - size_mm
        diags = np.linalg.norm(Q[:, :2] - Q[:, 2:], axis=2) - diag
        return np.concatenate([sides.ravel(), diags.ravel()]) / size_mm

    fit = least_squares(residuals, np.array([theta0, phi0, d0]), loss="soft_l1", f_scale=0.05)
    theta, phi, d = fit.x
    n = np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    P = _plane_points(fit.x, rays)
    if not fit.success or d <= 0 or P is None or np.any(P[:, 2] <= 0):
        return None
    return n, float(d)


def _ring_costs(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows of distances: the least within-ring sum of squares with one ring or two
    (split at any position, at least two points each), and the split used (0: one ring)."""
    Ds = np.sort(D, axis=1)
    n = Ds.shape[1]
    c1 = np.cumsum(Ds, axis=1)
    c2 = np.cumsum(Ds ** 2, axis=1)
    total = c2[:, -1] - c1[:, -1] ** 2 / n
    best, split = total.copy(), np.zeros(len(D), int)
    for k in range(2, n - 1):
        left = c2[:, k - 1] - c1[:, k - 1] ** 2 / k
        right = (c2[:, -1] - c2[:, k - 1]) - (c1[:, -1] - c1[:, k - 1]) ** 2 / (n - k)
        cost = left + right
        better = cost < best * 0.5  # a second ring must explain much more
        best = np.where(better, cost, best)
        split = np.where(better, k, split)
    return best, split


def ring_centre(points: np.ndarray) -> np.ndarray | None:
    """Centre of one ring, or of two concentric rings, of 2-D points, from any arc of them
    (None when the points do not outline rings): a grid search over centres scoring the
    spread of the distances within the ring(s), refined by a linear least-squares fit."""
    if len(points) < 3:
        return None
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = float((hi - lo).max())
    if extent <= 0:
        return None
    mid = (lo + hi) / 2
    g = np.linspace(-1.5 * extent, 1.5 * extent, 61)
    C = np.stack(np.meshgrid(mid[0] + g, mid[1] + g), axis=-1).reshape(-1, 2)
    D = np.linalg.norm(points[None] - C[:, None], axis=2)
    cost, split = _ring_costs(D)
    cost = cost / np.maximum(D.mean(axis=1), 1e-9) ** 2
    i = int(np.argmin(cost))
    c = C[i]
    b = (points ** 2).sum(axis=1)
    labels = np.zeros(len(points), int)
    for _ in range(3):
        d = np.linalg.norm(points - c, axis=1)
        if split[i] > 0:
            labels = (d > np.sort(d)[split[i] - 1]).astype(int)
        A = np.column_stack([2 * points, np.eye(labels.max() + 1)[labels]])
        c = np.linalg.lstsq(A, b, rcond=None)[0][:2]
    d = np.linalg.norm(points - c, axis=1)
    radii = np.array([d[labels == k].mean() for k in range(labels.max() + 1)])
    resid = float(np.sqrt(np.mean((d - radii[labels]) ** 2)))
    if not np.all(np.isfinite(c)) or resid > 0.06 * radii.mean() or radii.max() > 2.5 * extent:
        return None
    return np.asarray(c)


def _plane_basis(n: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.column_stack([u, v, n])


def _clip_front(foot: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Points of the prism's vertical edges that lie in front of the camera."""
    out = []
    for a, b in zip(foot, top, strict=True):
        for s in np.linspace(0.0, 1.0, 9):
            q = a + (b - a) * s
            if q[2] > 1.0:
                out.append(q)
    return np.asarray(out) if out else foot


def _project(P: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Camera-frame points (in front of the camera) to pixels."""
    if not np.any(dist):
        uvw = P @ np.asarray(K, np.float64).T
        return np.asarray(uvw[:, :2] / uvw[:, 2:3])
    img, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return np.asarray(img.reshape(-1, 2))


# --------------------------------------------------------------------------- masks


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes of a binary (0/255) mask."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 255)
    holes = cv2.bitwise_not(flood)[1:-1, 1:-1]
    return cv2.bitwise_or(mask, holes)


def keep_on_base(mask: np.ndarray, base_mask: np.ndarray | None) -> np.ndarray:
    """Keep the connected components touching the base region (else the largest)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return mask
    keep = np.zeros(n, np.uint8)
    if base_mask is not None:
        keep[labels[base_mask > 0]] = 255
        keep[0] = 0
    if not keep.any():
        keep[int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) + 1] = 255
    return np.asarray(keep[labels])


def _polygon_mask(shape: tuple[int, int], poly: np.ndarray | None) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    if poly is not None and len(poly) >= 3:
        cv2.fillPoly(m, [poly.reshape(-1, 1, 2)], 255)
    return m


def crop_box(shape: tuple[int, int], roi: np.ndarray | None, pad: float = 0.05
             ) -> tuple[int, int, int, int]:
    """Bounding box ``(x0, y0, x1, y1)`` of the ROI, padded and clipped to the image."""
    h, w = shape
    if roi is None or len(roi) < 3:
        return 0, 0, w, h
    x0, y0 = roi.min(axis=0)
    x1, y1 = roi.max(axis=0)
    px, py = pad * (x1 - x0), pad * (y1 - y0)
    bx0, by0 = int(max(0, np.floor(x0 - px))), int(max(0, np.floor(y0 - py)))
    bx1, by1 = int(min(w, np.ceil(x1 + px))), int(min(h, np.ceil(y1 + py)))
    if bx1 - bx0 < 16 or by1 - by0 < 16:
        return 0, 0, w, h
    return bx0, by0, bx1, by1


def sweep(mask: np.ndarray, prior: MarkerPrior, dz_mm: float,
          shift: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The mask swept along the base normal by ``dz_mm`` (negative: down), taking its pixels
    as points of the marker plane, in a crop whose top-left corner is at ``shift``."""
    h0 = prior.plane_homography(0.0)
    if h0 is None or dz_mm == 0 or not np.any(mask):
        return mask
    S = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]], [0.0, 0.0, 1.0]])
    S_inv = np.linalg.inv(S)
    to_plane = np.linalg.inv(h0) @ S

    def moved(z: float) -> np.ndarray:
        hz = prior.plane_homography(z)
        assert hz is not None
        return np.asarray(S_inv @ hz @ to_plane)

    ys, xs = np.nonzero(mask)
    probe = np.array([[xs.min(), ys.min()], [xs.max(), ys.min()], [xs.max(), ys.max()],
                      [xs.min(), ys.max()]], np.float64).reshape(-1, 1, 2)
    shift_px = cv2.perspectiveTransform(probe, moved(dz_mm)) - probe
    steps = int(np.clip(np.ceil(np.abs(shift_px).max() / 1.5), 1, 64))
    out = mask.copy()
    h, w = mask.shape
    for k in range(1, steps + 1):
        out = cv2.bitwise_or(out, cv2.warpPerspective(mask, moved(dz_mm * k / steps), (w, h),
                                                      flags=cv2.INTER_NEAREST))
    return out


def drop_floating(mask: np.ndarray, prior: MarkerPrior, shift: tuple[int, int],
                  ground_mm: float, min_gap: int) -> np.ndarray:
    """Remove what does not stand on the base: the object rests on the base, so below any
    of its pixels (toward the vertical vanishing point) lies more object or the base. A
    lower edge of the mask with at least ``min_gap`` px of background below it whose ray
    meets the ground (``ground_mm`` under the marker plane) outside the prism's foot, or
    not at all, is a background object seen beside or behind the limb: the run of mask
    pixels above that edge is removed."""
    if prior.plane is None or prior.foot_radius <= 0 or not np.any(mask):
        return mask
    K, centre, basis = prior.plane
    h, w = mask.shape
    edge = (mask > 0) & (cv2.erode(mask, np.ones((3, 3), np.uint8)) == 0)
    ys, xs = np.nonzero(edge)
    px = np.column_stack([xs + shift[0], ys + shift[1]]).astype(np.float64)
    vp = K @ -basis[:, 2]  # vanishing point of the downward vertical
    if abs(vp[2]) > 1e-9 * np.linalg.norm(vp):
        d = (vp[:2] / vp[2] - px) * np.sign(vp[2])
    else:
        d = np.tile(vp[:2], (len(px), 1))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    # The gap is looked for in the mask grown by 2 px, so that the outline of a side of
    # the limb (which runs along the vertical) is no lower edge.
    grown = cv2.dilate(mask, np.ones((5, 5), np.uint8))
    t = np.arange(4, min_gap + 4, dtype=np.float64)
    below = px[:, None, :] + t[None, :, None] * d[:, None, :] - np.asarray(shift, np.float64)
    bx, by = np.round(below[..., 0]).astype(int), np.round(below[..., 1]).astype(int)
    inside = (bx >= 0) & (bx < w) & (by >= 0) & (by < h)
    hit = np.zeros(bx.shape, bool)
    hit[inside] = grown[by[inside], bx[inside]] > 0
    gap = ~np.any(hit, axis=1)
    if not np.any(gap):
        return mask
    # The rays of the edge pixels with a gap below: where do they meet the ground?
    rays = np.linalg.solve(K, np.column_stack([px[gap], np.ones(int(gap.sum()))]).T).T
    up = basis[:, 2]
    ground = centre - ground_mm * up
    denom = rays @ up
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground @ up) / denom
    P = rays * s[:, None]
    r = np.linalg.norm((P - ground) @ basis[:, :2], axis=1)
    far = ~np.isfinite(s) | (s <= 0) | ~np.isfinite(r) | (r > prior.foot_radius)
    if not np.any(far):
        return mask
    idx = np.flatnonzero(gap)[far]
    length = int(np.hypot(h, w))
    t_up = np.arange(0, length, dtype=np.float64)
    col = px[idx][:, None, :] - t_up[None, :, None] * d[idx][:, None, :] - np.asarray(
        shift, np.float64)
    cx, cy = np.round(col[..., 0]).astype(int), np.round(col[..., 1]).astype(int)
    ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    on = np.zeros(cx.shape, bool)
    on[ok] = mask[cy[ok], cx[ok]] > 0
    run = np.cumprod(on, axis=1).astype(bool)
    out = mask.copy()
    out[cy[run], cx[run]] = 0
    log.debug("floating: %d edge pixels, %d px removed", len(idx),
              int(np.count_nonzero(mask)) - int(np.count_nonzero(out)))
    return out


def _sweep_reach(prior: MarkerPrior, depth_mm: float, shift: tuple[int, int],
                 shape: tuple[int, int]) -> int:
    """The farthest (px, rounded up, plus a margin) that sweeping by +-``depth_mm`` moves
    a point of a crop of ``shape`` at ``shift``: a part of a mask is swept within its box
    grown by this much, which gives the same pixels as sweeping the whole crop."""
    h, w = shape
    h0 = prior.plane_homography(0.0)
    if h0 is None:
        return max(h, w)
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    pts = (np.column_stack([gx.ravel(), gy.ravel()]) + np.asarray(shift, np.float64)).reshape(-1, 1, 2)
    reach = 0.0
    for z in (depth_mm, -depth_mm):
        hz = prior.plane_homography(z)
        if hz is None:
            return max(h, w)
        moved = cv2.perspectiveTransform(pts, hz @ np.linalg.inv(h0))
        reach = max(reach, float(np.abs(moved - pts).max()))
    return int(np.ceil(reach)) + 3


def add_base_sides(image: np.ndarray, mask: np.ndarray, prior: MarkerPrior, depth_mm: float,
                   shift: tuple[int, int], paper: np.ndarray | None,
                   min_contrast: float = 12.0) -> np.ndarray:
    """Add the base's side faces under the mask's outline, ``depth_mm`` deep.

    Each connected part of the band that sweeping the mask down adds is taken when

    * the strip of the mask just above it is the base's white top (its median grey at
      least 0.8 of the paper's, the bright grey of the marker outline ``paper``): where
      the mask already holds the side faces, that strip is the dark side face and the
      band is ground;
    * and the band does not look like what lies beyond it, one more band down (median
      colours at least ``min_contrast`` apart in CIELAB; not tested where nothing lies
      beyond, or less than a quarter of the band's area, out of the crop): for a base
      with no side faces seen (a sheet on the floor) the band is floor, as is what lies
      beyond."""
    swept = sweep(mask, prior, -depth_mm, shift)
    band = (swept > 0) & (mask == 0)
    if np.count_nonzero(band) < 16:
        return mask
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB).astype(np.float32) if image.ndim == 3 else \
        gray[..., None].astype(np.float32)
    if paper is not None and np.any(paper):
        level = float(np.percentile(gray[paper > 0], 75))
    else:
        level = float(np.percentile(gray[mask > 0], 75))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(band.astype(np.uint8), connectivity=8)
    out = mask.copy()
    h, w = mask.shape
    reach = _sweep_reach(prior, depth_mm, shift, (h, w))
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < 8:
            continue
        x, y, bw, bh = stats[k, :4]
        bx0, by0 = max(0, x - reach), max(0, y - reach)
        bx1, by1 = min(w, x + bw + reach), min(h, y + bh + reach)
        box = (slice(by0, by1), slice(bx0, bx1))
        sel = comp[box] == k
        sel_u8 = sel.astype(np.uint8) * 255
        local = (shift[0] + bx0, shift[1] + by0)
        above = (sweep(sel_u8, prior, depth_mm, local) > 0) & (mask[box] > 0)
        beyond = (sweep(sel_u8, prior, -depth_mm, local) > 0) & (swept[box] == 0)
        if not np.any(above):
            continue
        med = float(np.median(gray[box][above]))
        if np.count_nonzero(beyond) >= max(8, 0.25 * np.count_nonzero(sel)):
            contrast = float(np.linalg.norm(np.median(lab[box][sel], axis=0)
                                            - np.median(lab[box][beyond], axis=0)))
        else:  # the band runs out of the crop: nothing (or too little) to compare it with
            contrast = float("inf")
        log.debug("base side part %d: %d px, strip above %.0f (paper %.0f), contrast %.1f", k,
                  np.count_nonzero(sel), med, level, contrast)
        if med >= 0.8 * level and contrast >= min_contrast:
            out[box][sel] = 255
    return out


@dataclass
class FrameMask:
    mask: np.ndarray
    markers: int
    flags: list[str]


def grabcut_mask(image: np.ndarray, init: np.ndarray, size: int, iterations: int) -> np.ndarray:
    """GrabCut on ``image`` with an initial GC_* label map, at most ``size`` px on the long side;
    returns a 0/255 mask at the image's size."""
    h, w = image.shape[:2]
    s = min(1.0, size / max(h, w))
    if s < 1.0:
        sw, sh = max(8, round(w * s)), max(8, round(h * s))
        small = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
        lab = cv2.resize(init, (sw, sh), interpolation=cv2.INTER_NEAREST)
    else:
        small, lab = image, init.copy()
    if not np.any((lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)) or \
            not np.any((lab == cv2.GC_BGD) | (lab == cv2.GC_PR_BGD)):
        fg = (lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)
        out = np.where(fg, 255, 0).astype(np.uint8)
    else:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(0)  # GrabCut's k-means start draws from OpenCV's RNG: same input, same mask
        cv2.grabCut(small, lab, (0, 0, 0, 0), bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
        out = np.where((lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD), 255, 0).astype(np.uint8)
    if s < 1.0:
        up = cv2.resize(out.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        out = np.where(up >= 127.5, 255, 0).astype(np.uint8)
    return out


def _model_mask(crop: np.ndarray, model: OnnxSegmenter, threshold: float, roi: np.ndarray,
                base: np.ndarray | None, seed: np.ndarray | None) -> np.ndarray:
    """Model mask of a crop: a first pass over the whole crop, then a second pass on the
    box around the object found (more model pixels on the object's outline)."""
    ch, cw = crop.shape[:2]
    m: np.ndarray = np.where(model.probability(crop) >= threshold, 255, 0).astype(np.uint8)
    m = cv2.bitwise_and(m, roi)
    m = keep_on_base(m, seed)
    if base is not None:
        m = cv2.bitwise_or(m, base)
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return m
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    px, py = 0.08 * (x1 - x0) + 4, 0.08 * (y1 - y0) + 4
    bx0, by0 = int(max(0, x0 - px)), int(max(0, y0 - py))
    bx1, by1 = int(min(cw, x1 + px)), int(min(ch, y1 + py))
    if (bx1 - bx0) * (by1 - by0) > 0.7 * cw * ch:
        return m
    sub = np.where(model.probability(crop[by0:by1, bx0:bx1]) >= threshold, 255, 0).astype(np.uint8)
    out: np.ndarray = np.zeros_like(m)
    out[by0:by1, bx0:bx1] = sub
    out = cv2.bitwise_and(out, roi)
    out = keep_on_base(out, seed)
    if base is not None:
        out = cv2.bitwise_or(out, base)
    # A tight crop can change what the model finds salient (e.g. it drops the base when
    # the base fills the crop): keep the second pass only when it agrees with the first.
    return out if mask_iou(out, m) >= 0.9 else m


def segment_frame(image: np.ndarray, cfg: MasksConfig, prior: MarkerPrior | None,
                  model: OnnxSegmenter | None) -> FrameMask:
    """Mask (0/255, image size) of the limb and its marker base in one BGR frame."""
    h, w = image.shape[:2]
    flags: list[str] = []
    if prior is None:
        flags.append("no_markers")
    roi = prior.roi if prior is not None else None
    base = prior.base if prior is not None else None
    x0, y0, x1, y1 = crop_box((h, w), roi)
    crop = image[y0:y1, x0:x1]
    ch, cw = crop.shape[:2]
    shift = np.array([x0, y0], np.int32)
    roi_c: np.ndarray
    # a plane and ring fitted to a few markers seen from low down can be far off: the
    # tighter bounds and the floating-part test need markers around the base
    sure = prior is not None and prior.n_markers >= cfg.min_markers_for_bounds
    if prior is not None and prior.bounds and sure:
        roi_c = np.zeros((ch, cw), np.uint8)
        for poly in prior.bounds:
            roi_c = cv2.bitwise_or(roi_c, _polygon_mask((ch, cw), poly - shift))
    elif roi is not None:
        roi_c = _polygon_mask((ch, cw), roi - shift)
    else:
        roi_c = np.full((ch, cw), 255, np.uint8)
    base_c = _polygon_mask((ch, cw), base - shift) if base is not None else None
    quads_c = np.zeros((ch, cw), np.uint8)
    if prior is not None:
        for q in prior.quads:
            cv2.fillConvexPoly(quads_c, (q - shift).reshape(-1, 1, 2), 255)
    seed_c = None
    if base_c is not None:
        k = max(3, int(0.03 * float(np.hypot(ch, cw))) | 1)
        seed_c = cv2.dilate(base_c, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        if prior is not None and prior.column is not None:
            seed_c = cv2.bitwise_or(seed_c, _polygon_mask((ch, cw), prior.column - shift))
    if cfg.backend == "onnx":
        if model is None:
            raise ValueError("the onnx backend needs a model")
        m = _model_mask(crop, model, cfg.threshold, roi_c, base_c, seed_c)
        if cfg.refine == "grabcut":
            # The model keeps the limb's outline; GrabCut, seeded with the model's mask and
            # the marker outline as object, may only add to it (the parts of the base that a
            # salient-object model leaves out when the base fills the view).
            init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
            init[roi_c > 0] = cv2.GC_PR_BGD
            init[m > 0] = cv2.GC_PR_FGD
            k = max(3, int(0.02 * float(np.hypot(ch, cw))) | 1)
            init[cv2.erode(m, np.ones((k, k), np.uint8)) > 0] = cv2.GC_FGD
            init[quads_c > 0] = cv2.GC_FGD
            extra = grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)
            extra = keep_on_base(cv2.bitwise_and(extra, roi_c), seed_c)
            m = cv2.bitwise_or(m, extra)
    else:
        init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
        if roi is None:
            mx, my = cw // 5, ch // 5
            init[my:ch - my, mx:cw - mx] = cv2.GC_PR_BGD
            init[ch // 3:2 * ch // 3, cw // 3:2 * cw // 3] = cv2.GC_PR_FGD
        else:
            init[roi_c > 0] = cv2.GC_PR_BGD
            if base_c is not None:
                init[base_c > 0] = cv2.GC_PR_FGD
            if prior is not None and prior.column is not None:
                # The markers surround the object: the column over their centre is on it.
                init[_polygon_mask((ch, cw), prior.column - shift) > 0] = cv2.GC_FGD
            init[quads_c > 0] = cv2.GC_FGD
        m = grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)
        m = cv2.bitwise_and(m, roi_c)
    m = keep_on_base(m, seed_c)
    if prior is not None and cfg.drop_floating and sure:
        gap = max(4, int(0.03 * float(np.hypot(ch, cw))))
        kept = keep_on_base(drop_floating(m, prior, (x0, y0), cfg.base_thickness_mm, gap), seed_c)
        dropped = (m > 0) & (kept == 0)
        if np.count_nonzero(dropped) > 0.001 * ch * cw:
            # What was dropped is a background object: with its colours as background,
            # GrabCut may remove the rest of it (e.g. where it shows above the limb's top).
            init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
            init[kept > 0] = cv2.GC_PR_FGD
            if base_c is not None:
                init[base_c > 0] = cv2.GC_FGD
            if prior is not None and prior.column is not None:
                init[(_polygon_mask((ch, cw), prior.column - shift) > 0) & (kept > 0)] = \
                    cv2.GC_FGD
            cut = keep_on_base(cv2.bitwise_and(
                kept, grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)), seed_c)
            # A cut that takes a large part of the object is taking the limb: refused.
            log.debug("cut after dropping %d px: %d of %d px removed", np.count_nonzero(dropped),
                      np.count_nonzero(kept) - np.count_nonzero(cut), np.count_nonzero(kept))
            if np.count_nonzero(kept) - np.count_nonzero(cut) <= 0.25 * np.count_nonzero(kept):
                kept = cut
        m = kept
    if base_c is not None:
        m = cv2.bitwise_or(m, base_c)
    if prior is not None and cfg.base_thickness_mm > 0:
        paper = cv2.bitwise_and(base_c, cv2.bitwise_not(quads_c)) if base_c is not None else None
        m = add_base_sides(crop, m, prior, cfg.base_thickness_mm, (x0, y0), paper)
    m = fill_holes(m)
    full = np.zeros((h, w), np.uint8)
    full[y0:y1, x0:x1] = m
    if not np.any(full):
        flags.append("empty")
    else:
        edge = np.concatenate([full[0], full[-1], full[:, 0], full[:, -1]])
        if np.any(edge):
            flags.append("touches_border")
    return FrameMask(full, prior.n_markers if prior is not None else 0, flags)


def hull_consistent(masks: Sequence[np.ndarray], poses: Sequence[tuple[np.ndarray, np.ndarray]],
                    K: np.ndarray, dist: np.ndarray, radius_mm: float, foot_radius_mm: float,
                    z_range_mm: tuple[float, float, float], voxel_mm: float, votes: int,
                    min_fraction: float = 0.0) -> list[np.ndarray]:
    """The masks cut to their common visual hull: what a mask holds must be inside the
    masks of the other views too.

    Voxels (``voxel_mm``, marker frame) fill the object's bound: a cylinder of
    ``radius_mm`` about the z axis from the marker plane up to ``z_range_mm[2]`` (the
    limb) and a slab of ``foot_radius_mm`` from ``z_range_mm[0]`` to ``z_range_mm[1]``
    (the base). A voxel is carved when at least ``votes`` views (``poses``:
    ``x_cam = R X + t``, mm), and at least ``min_fraction`` of the views that see it,
    see it outside their masks, grown by half a voxel (one wrong mask carves nothing);
    each mask is then cut to the splat of the voxels left, grown by half a voxel and
    2 px, so its outline stays its own. A patch of ground or
    background that a single view took for the base is not in the other views' masks
    and goes."""
    h, w = masks[0].shape
    v = float(voxel_mm)
    z_lo, z_hi, z_top = z_range_mm
    r = max(radius_mm, foot_radius_mm)
    g = np.arange(-r, r + 1e-9, v)
    zs = np.arange(z_lo, z_top + 1e-9, v)
    X, Y = np.meshgrid(g, g, indexing="ij")
    rr = np.hypot(X, Y).ravel()
    cols = []
    for z in zs:
        sel = ((rr <= radius_mm) & (0.0 <= z)) | ((rr <= foot_radius_mm) & (z_lo <= z <= z_hi))
        if np.any(sel):
            cols.append(np.column_stack([X.ravel()[sel], Y.ravel()[sel], np.full(sel.sum(), z)]))
    P = np.concatenate(cols)

    def pixels(R: np.ndarray, t: np.ndarray, pts: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pixel columns, rows, in-image flags and depths (mm) of ``pts``."""
        Xc = pts @ np.asarray(R, np.float64).T + np.asarray(t, np.float64)
        front = Xc[:, 2] > 1.0
        uv = np.full((len(pts), 2), -1, np.int64)
        if np.any(front):
            uv[front] = np.round(_project(Xc[front], K, dist)).astype(np.int64)
        ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        return uv[:, 0], uv[:, 1], ok, Xc[:, 2]

    def disc(radius_px: float) -> np.ndarray:
        k = 2 * int(np.ceil(radius_px)) + 1
        return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

    half = 0.87 * float(K[0, 0]) * v  # half a voxel's diagonal, in px at 1 mm depth
    outside = np.zeros(len(P), np.int32)
    seen = np.zeros(len(P), np.int32)
    for m, (R, t) in zip(masks, poses, strict=True):
        u, vv, ok, z = pixels(R, t, P)
        if not np.any(ok):
            continue
        grown = cv2.dilate(m, disc(half / float(np.median(z[ok]))))
        hit = np.zeros(len(P), bool)
        hit[ok] = grown[vv[ok], u[ok]] > 0
        outside += ok & ~hit
        seen += ok
    kept = P[(outside < votes) | (outside < min_fraction * seen)]
    out = []
    for m, (R, t) in zip(masks, poses, strict=True):
        u, vv, ok, z = pixels(R, t, kept)
        if not np.any(ok):
            out.append(np.zeros_like(m))
            continue
        centres = np.zeros((h, w), np.uint8)
        centres[vv[ok], u[ok]] = 255
        # fill between the voxel centres (grown by the near voxels' size), half a voxel
        # more and 2 px
        splat = cv2.dilate(centres, disc(1.5 * half / float(np.percentile(z[ok], 2)) + 2.0))
        out.append(cv2.bitwise_and(m, splat))
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two binary masks (1.0 when both are empty)."""
    a, b = a > 0, b > 0
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else int(np.count_nonzero(a & b)) / union


def describe_model(model: OnnxSegmenter | None) -> dict[str, Any]:
    if model is None:
        return {}
    return {"model": str(model.path), "input_size": list(model.size)}
