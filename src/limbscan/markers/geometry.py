"""Poses, projection, single-tag PnP and triangulation (conventions in :mod:`limbscan.markers`),
and the types of corner observations."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from limbscan.markers.dictionary import square_points

Corners = np.ndarray  # (4, 2) float64, ArUco order
FrameObservations = dict[int, Corners]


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


def undistort_points(pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel coordinates with the lens distortion removed (same K), iterated to 1e-9 px."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    out = cv2.undistortPoints(np.asarray(pts, np.float64).reshape(-1, 1, 2), K, dist, R=None, P=K,
                              criteria=criteria)
    return np.asarray(out).reshape(-1, 2)


def distort_points(pts: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Undistorted pixel coordinates (same K) back to the distorted image's pixels."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    xn = np.column_stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1],
                          np.ones(len(pts))])
    out, _ = cv2.projectPoints(xn, np.zeros(3), np.zeros(3), K, dist)
    return np.asarray(out).reshape(-1, 2)


def triangulate(K: np.ndarray, poses: Sequence[np.ndarray], uv: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen at ``uv`` (n, 2) by cameras ``poses``."""
    rows = []
    for T, (u, v) in zip(poses, uv, strict=True):
        P = K @ T[:3, :]
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    _, _, vt = np.linalg.svd(np.asarray(rows))
    X = vt[-1]
    return np.asarray(X[:3] / X[3])
