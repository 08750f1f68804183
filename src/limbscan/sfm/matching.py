"""Feature matching (stage D): exhaustive, sequential or pose-based pairs, and the
check of the verified matches against the marker-map poses."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from limbscan.fileio import write_text
from limbscan.records import MarkerPose


def pose_pairs(names: Sequence[str], poses: dict[str, MarkerPose], neighbours: int,
               max_angle_deg: float = 60.0) -> list[tuple[str, str]]:
    """Image pairs to match, from the marker-map camera poses.

    Each posed image is paired with its ``neighbours`` nearest camera centres among
    those whose viewing directions differ by less than ``max_angle_deg`` (they see
    the same side of the limb). Images without a marker pose are paired with their
    neighbours in frame order (half before, half after) and with the posed
    images nearest to those in frame order."""
    pairs: set[tuple[str, str]] = set()
    posed = [n for n in names if n in poses]
    if posed:
        centres = np.array([poses[n].centre for n in posed])
        axes = np.array([poses[n].axis for n in posed])
        dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        cos = np.clip(axes @ axes.T, -1.0, 1.0)
        dist[cos < np.cos(np.radians(max_angle_deg))] = np.inf
        np.fill_diagonal(dist, np.inf)
        for i in range(len(posed)):
            order = np.argsort(dist[i])[:neighbours]
            for j in order:
                if np.isfinite(dist[i, j]):
                    a, b = sorted((posed[i], posed[int(j)]))
                    pairs.add((a, b))
    half = max(1, neighbours // 2)
    for i, name in enumerate(names):
        if name in poses:
            continue
        for j in range(max(0, i - half), min(len(names), i + half + 1)):
            if j != i:
                a, b = sorted((name, names[j]))
                pairs.add((a, b))
    return sorted(pairs)


def _matching_options(threads: int) -> pycolmap.FeatureMatchingOptions:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = threads
    opts.use_gpu = False
    return opts


def match_features(
    database: Path,
    matcher: str,
    names: Sequence[str],
    poses: dict[str, MarkerPose],
    neighbours: int,
    threads: int,
    pairs_file: Path,
    max_pair_angle_deg: float = 60.0,
) -> int:
    """Match and verify image pairs in ``database``; return the number of pairs tried."""
    verification = pycolmap.TwoViewGeometryOptions()
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=_matching_options(threads),
                                  verification_options=verification, device=pycolmap.Device.cpu)
        n = len(names)
        return n * (n - 1) // 2
    if matcher == "sequential":
        seq = pycolmap.SequentialPairingOptions()
        seq.overlap = neighbours
        seq.quadratic_overlap = False
        seq.loop_detection = False  # loop detection downloads a vocabulary tree
        pycolmap.match_sequential(database, matching_options=_matching_options(threads),
                                  pairing_options=seq, verification_options=verification,
                                  device=pycolmap.Device.cpu)
        n = len(names)
        return sum(min(neighbours, n - 1 - i) for i in range(n))
    if matcher == "poses":
        pairs = pose_pairs(names, poses, neighbours, max_pair_angle_deg)
        write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in pairs))
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = pairs_file
        pycolmap.match_image_pairs(database, matching_options=_matching_options(threads),
                                   pairing_options=imported, verification_options=verification,
                                   device=pycolmap.Device.cpu)
        return len(pairs)
    raise ValueError(f"unknown matcher {matcher!r}")


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def filter_matches_by_poses(database: Path, poses: dict[str, MarkerPose], max_error_px: float,
                            min_inliers: int = 15) -> dict[str, int]:
    """Drop verified matches that contradict the marker-map poses.

    For a pair of frames that both have a marker pose, the relative pose fixes the
    epipolar geometry; inlier matches whose Sampson distance to it exceeds
    ``max_error_px`` are removed, and a pair left with fewer than ``min_inliers`` is
    deleted. COLMAP's own verification cannot tell a marker from an identical-looking
    one elsewhere on the ring (both are consistent with some two-view geometry of the
    plane); the marker poses can. Returns counts of pairs/matches checked and removed."""
    stats = {"pairs_checked": 0, "pairs_removed": 0, "matches_checked": 0, "matches_removed": 0}
    db = pycolmap.Database.open(database)
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        images = {img.image_id: img for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        keypoints: dict[int, np.ndarray] = {}
        updates: list[tuple[int, int, Any | None]] = []
        for pair_id, geom in zip(pair_ids, geometries, strict=True):
            i1, i2 = (int(v) for v in pycolmap.pair_id_to_image_pair(pair_id))
            p1, p2 = poses.get(images[i1].name), poses.get(images[i2].name)
            matches = np.asarray(geom.inlier_matches)
            if p1 is None or p2 is None or len(matches) == 0:
                continue
            for i in (i1, i2):
                if i not in keypoints:
                    keypoints[i] = np.asarray(db.read_keypoints(i))[:, :2]
            K1 = cameras[images[i1].camera_id].calibration_matrix()
            K2 = cameras[images[i2].camera_id].calibration_matrix()
            R = p2.R @ p1.R.T
            t = p2.t - R @ p1.t
            F = np.linalg.inv(K2).T @ _skew(t) @ R @ np.linalg.inv(K1)
            x1 = np.column_stack([keypoints[i1][matches[:, 0]], np.ones(len(matches))])
            x2 = np.column_stack([keypoints[i2][matches[:, 1]], np.ones(len(matches))])
            Fx1 = x1 @ F.T
            Ftx2 = x2 @ F
            num = np.einsum("ij,ij->i", x2, Fx1) ** 2
            den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
            keep = num / np.maximum(den, 1e-12) <= max_error_px ** 2
            stats["pairs_checked"] += 1
            stats["matches_checked"] += len(matches)
            stats["matches_removed"] += int((~keep).sum())
            if keep.all():
                continue
            if keep.sum() < min_inliers:
                updates.append((i1, i2, None))
                stats["pairs_removed"] += 1
            else:
                geom.inlier_matches = matches[keep]
                updates.append((i1, i2, geom))
        for i1, i2, g in updates:
            if g is None:
                db.delete_two_view_geometry(i1, i2)
            else:
                db.update_two_view_geometry(i1, i2, g)
    finally:
        db.close()
    return stats
