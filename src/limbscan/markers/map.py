"""The marker map: tag and camera poses, multi-tag PnP, incremental building and the
marker frame."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from limbscan.markers.dictionary import square_points
from limbscan.markers.geometry import (
    Corners,
    FrameObservations,
    invert,
    pose_matrix,
    project,
    rms,
    tag_pose_candidates,
)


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


def seed_images(observations: Mapping[str, FrameObservations]) -> list[str]:
    """Images to start a map from, best first: most tags seen, then by name."""
    names = sorted(n for n, t in observations.items() if t)
    return sorted(names, key=lambda n: -len(observations[n]))


def build_map(observations: Mapping[str, FrameObservations], K: np.ndarray, size_mm: float,
              seed: str | None = None) -> MarkerMap:
    """Incremental initial map: start from ``seed`` (default: the image seeing most tags),
    then keep adding the image that sees most tags already in the map (registering it by
    multi-tag PnP and placing the new tags it sees). Images that cannot be registered
    are left out.
    """
    frames = {n: t for n, t in observations.items() if t}
    m = MarkerMap(size_mm, {}, {})
    if not frames:
        return m
    if seed is None or seed not in frames:
        seed = seed_images(frames)[0]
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
