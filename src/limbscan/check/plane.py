"""A quick map of a flat marker base: every tag's place in the base plane (2D) from the
frames' plane-to-image homographies, then every frame's camera from its tags.

The printed markers lie on one flat base (the marker stage requires it, within
``markers.max_planarity_rms_mm``), so a tag has three unknowns (x, y, rotation) instead of
six. The map is solved by alternation: every frame posed from all its placed tags (planar
PnP), every tag refitted, as a square of the printed side, to its corners' rays meeting the
plane in all its frames. No bundle adjustment: on quick integer-pixel corners it is as good
as the check needs (camera directions within a degree or two) and takes a fraction of a
second.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from limbscan.markers.dictionary import square_points
from limbscan.markers.geometry import tag_pose_candidates

PASSES = 4
REFINE_FRAMES = 60
"""Frames (spread over the capture) the tags are refined from."""
MAX_FRAME_RMS_PX = 3.0
"""Frames whose placed tags reproject worse than this (px) do not move the tags."""


def _rigid_square(points: np.ndarray, size_mm: float) -> np.ndarray:
    """The square of side ``size_mm`` (corners 4x2, ArUco order) nearest ``points`` (a 2D
    rigid fit, no scale: the printed side is known)."""
    q = square_points(size_mm)[:, :2]
    cp, cq = points.mean(axis=0), q.mean(axis=0)
    u, _, vt = np.linalg.svd((q - cq).T @ (points - cp))
    d = np.diag([1.0, float(np.sign(np.linalg.det(vt.T @ u.T)))])
    r = vt.T @ d @ u.T
    return np.asarray((q - cq) @ r.T + cp)


def _to_plane(T: np.ndarray, K: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Where the rays of image points meet the plane z = 0 of a camera ``T`` (x_cam = R X + t)."""
    R, t = T[:3, :3], T[:3, 3]
    rays = np.c_[corners, np.ones(len(corners))] @ np.linalg.inv(K).T @ R   # R^T K^-1 uv
    centre = -R.T @ t
    lam = -centre[2] / np.where(np.abs(rays[:, 2]) < 1e-12, 1e-12, rays[:, 2])
    return np.asarray((centre + lam[:, None] * rays)[:, :2])


def _misfit(points: np.ndarray, size_mm: float) -> float:
    return float(np.sqrt(np.mean(np.sum((points - _rigid_square(points, size_mm)) ** 2, axis=1))))


def _seed(tags: Mapping[int, np.ndarray], K: np.ndarray, size_mm: float) -> dict[int, np.ndarray]:
    """The tags of one frame in the plane of the one of them (and of its two mirror poses)
    that makes all of them most square: a tag's plane, seen alone, may be tilted either way."""
    best: tuple[float, dict[int, np.ndarray]] | None = None
    for c in tags.values():
        for T, _ in tag_pose_candidates(c, K, size_mm):
            placed = {j: _to_plane(T, K, q) for j, q in tags.items()}
            err = float(np.mean([_misfit(p, size_mm) for p in placed.values()]))
            if best is None or err < best[0]:
                best = (err, {j: _rigid_square(p, size_mm) for j, p in placed.items()})
    return best[1] if best else {}


def _spread(frames: Mapping[str, dict[int, np.ndarray]], limit: int
            ) -> dict[str, dict[int, np.ndarray]]:
    """Up to ``limit`` of ``frames`` spread over them (in their order): the one seeing most
    tags in each of ``limit`` equal runs."""
    names = list(frames)
    if len(names) <= limit:
        return dict(frames)
    runs = np.array_split(np.arange(len(names)), limit)
    return {names[max(r, key=lambda k: len(frames[names[k]]))]: frames[names[max(
        r, key=lambda k: len(frames[names[k]]))]] for r in runs}


def plane_layout(observations: Mapping[str, Mapping[int, np.ndarray]], K: np.ndarray,
                 size_mm: float) -> dict[int, np.ndarray]:
    """Corners (4x2, mm, ArUco order) of every tag in the base plane, in an arbitrary
    in-plane frame, from the frames seeing two or more tags (corners undistorted, pixels of
    the camera ``K``)."""
    frames = {n: dict(t) for n, t in observations.items() if len(t) >= 2}
    if not frames:
        return {}
    seed = max(sorted(frames), key=lambda n: len(frames[n]))
    layout = _seed(frames[seed], K, size_mm)
    # place tags frame by frame, the frame seeing most placed tags first
    remaining = set(frames) - {seed}
    while remaining:
        best = max(sorted(remaining), key=lambda n: sum(i in layout for i in frames[n]))
        if sum(i in layout for i in frames[best]) < 2:
            break
        remaining.discard(best)
        posed = plane_pose(layout, frames[best], K)
        if posed is None or posed[1] > MAX_FRAME_RMS_PX:
            continue
        for i, c in frames[best].items():
            if i not in layout:
                layout[i] = _rigid_square(_to_plane(posed[0], K, c), size_mm)
    # alternate: every frame posed from all placed tags, every tag from all its frames
    refine = _spread(frames, REFINE_FRAMES)
    for _ in range(PASSES):
        back: dict[int, list[np.ndarray]] = {}
        for tags in refine.values():
            posed = plane_pose(layout, tags, K)
            if posed is None or posed[1] > MAX_FRAME_RMS_PX:
                continue
            ids = list(tags)
            plane = _to_plane(posed[0], K, np.concatenate([tags[i] for i in ids]))
            for k, i in enumerate(ids):
                back.setdefault(i, []).append(plane[4 * k:4 * k + 4])
        if not back:
            break
        layout = {i: _rigid_square(np.mean(v, axis=0), size_mm) for i, v in back.items()}
    return layout


def marker_frame_2d(layout: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
    """The layout in the marker frame's plane: the origin at the centroid of the tag centres,
    x toward the lowest-id tag (the marker stage's convention, z = 0 the base)."""
    ids = sorted(layout)
    centres = np.stack([layout[i].mean(axis=0) for i in ids])
    origin = centres.mean(axis=0)
    x = centres[0] - origin
    if np.linalg.norm(x) < 1e-9:     # one tag at the origin: its own x axis
        x = layout[ids[0]][1] - layout[ids[0]][0]
    x /= np.linalg.norm(x)
    r = np.array([x, [-x[1], x[0]]])
    return {i: (c - origin) @ r.T for i, c in layout.items()}


def plane_pose(layout: Mapping[int, np.ndarray], tags: Mapping[int, np.ndarray], K: np.ndarray
               ) -> tuple[np.ndarray, float] | None:
    """Camera pose (4x4, x_cam = R X + t, the plane at z = 0) of a frame seeing two or more
    placed tags, and its reprojection RMS (px); None otherwise."""
    known = [i for i in tags if i in layout]
    if len(known) < 2:
        return None
    obj = np.concatenate([np.c_[layout[i], np.zeros(4)] for i in known])
    img = np.concatenate([tags[i] for i in known])
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return T, err
