"""What the ArUco markers of a frame say about where the object is (stage B's prior).

:func:`marker_prior`: from the markers detected in a frame (each posed with IPPE on its
known size), the outline of the base in the image, the projected prism over it up to
``max_height_mm`` (nothing of the object lies outside it), tighter bounds and a seed
column above the base centre. :func:`map_prior`: the same from every marker of stage
C's map, projected with the frame's pose.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from limbscan.config import MasksConfig
from limbscan.markers.dictionary import get_dictionary
from limbscan.records import MarkerPose

log = logging.getLogger(__name__)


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
    """A plain OpenCV detector for the frame priors (stage C's own detector measures the
    corners far more carefully; a prior only needs the outline of the base)."""
    d = get_dictionary(dictionary)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(d, params)


def detect_markers(detector: cv2.aruco.ArucoDetector, image_bgr: np.ndarray,
                   marker_ids: Collection[int] = ()) -> tuple[list[np.ndarray], list[int]]:
    """Corners and ids of the markers in an image; with ``marker_ids`` (``markers.marker_ids``,
    the ids printed on the base) only those."""
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return [], []
    found = [(c.reshape(4, 2).astype(np.float64), int(i)) for c, i in zip(corners, ids.ravel(),
                                                                           strict=True)
             if not marker_ids or int(i) in marker_ids]
    return [c for c, _ in found], [i for _, i in found]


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


def frame_prior(image: np.ndarray, K: np.ndarray, dist: np.ndarray, cfg: MasksConfig,
                pose: MarkerPose | None, map_corners: Sequence[np.ndarray], map_size_mm: float,
                detector: cv2.aruco.ArucoDetector | None, size_mm: float,
                marker_ids: Collection[int] = ()) -> tuple[MarkerPrior | None, str]:
    """A frame's prior and where it comes from: ``map`` (:func:`map_prior` with the
    frame's ``pose`` from stage C), else ``frame`` (:func:`marker_prior` on the markers
    ``detector`` finds in ``image``), else ``none``."""
    prior, source = None, "none"
    if pose is not None:
        prior = map_prior(map_corners, pose.R, pose.t, K, dist, map_size_mm,
                          cfg.max_height_mm, cfg.footprint_margin, cfg.base_thickness_mm)
        source = "map" if prior is not None else "none"
    if prior is None and detector is not None:
        corners, _ = detect_markers(detector, image, marker_ids)
        prior = marker_prior(corners, K, dist, size_mm,
                             cfg.max_height_mm, cfg.footprint_margin, cfg.base_thickness_mm)
        source = "frame" if prior is not None else "none"
    return prior, source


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
