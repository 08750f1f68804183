"""Camera intrinsics, camera placement (:func:`look_at`) and handheld acquisition paths
around the phantom.

Poses follow OpenCV: ``x_cam = R @ X_world + t``, x right, y down, z forward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from limbscan.inputs import CameraIntrinsics

RING_ELEVATIONS_DEG = (8.0, 28.0, 52.0)
"""Low, eye-level and high-angle rings (elevation of the camera above the aim point)."""


@dataclass(frozen=True)
class Pose:
    R: np.ndarray
    t: np.ndarray
    ring: int
    """0 low, 1 eye level, 2 high (the nearest ring for transition frames)."""

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


def intrinsics(width: int, height: int, focal_equiv_mm: float, distortion: tuple[float, float] | None,
               ) -> CameraIntrinsics:
    """A phone-like camera: 35 mm-equivalent focal length on the frame's diagonal, a
    principal point slightly off centre, square pixels."""
    diag = math.hypot(width, height)
    f = focal_equiv_mm / math.hypot(36.0, 24.0) * diag
    cx = (width - 1) / 2.0 + 0.004 * width
    cy = (height - 1) / 2.0 - 0.003 * height
    if distortion is None:
        return CameraIntrinsics("PINHOLE", width, height, f, f, cx, cy)
    k1, k2 = distortion
    return CameraIntrinsics("OPENCV", width, height, f, f, cx, cy, k1, k2, 0.0, 0.0, 0.0)


def look_at(centre: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0),
            ) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` (``x_cam = R X + t``, OpenCV axes) of a camera at ``centre``
    looking at ``target``, level horizon: the image's x axis is perpendicular to ``up`` (to
    world y when the camera looks along ``up``).

    The one camera-placement helper of the synthetic scans, the test scenes
    (:mod:`limbscan.synth.scenes`) and the tests' board renders."""
    z = np.asarray(target, float) - np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ np.asarray(centre, float)


class Jitter:
    """Smooth handheld shake: a sum of random sinusoids per degree of freedom."""

    def __init__(self, rng: np.random.Generator, n_dof: int, n_terms: int = 6,
                 f_lo: float = 0.08, f_hi: float = 1.5) -> None:
        self.freq = rng.uniform(f_lo, f_hi, size=(n_dof, n_terms))
        self.phase = rng.uniform(0, 2 * np.pi, size=(n_dof, n_terms))
        amp = rng.uniform(0.5, 1.0, size=(n_dof, n_terms)) / np.sqrt(n_terms / 2.0)
        self.amp = amp / (1.0 + self.freq)  # slower motions are larger

    def __call__(self, t: float) -> np.ndarray:
        return (self.amp * np.sin(2 * np.pi * self.freq * t + self.phase)).sum(axis=1)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x)


def ring_path(rng: np.random.Generator, n_frames: int, fps: float, distance_mm: float,
              aim_z_mm: float, jitter_mm: float = 8.0, jitter_deg: float = 1.2,
              azimuth_gap_deg: float = 0.0) -> list[Pose]:
    """A continuous handheld walk: one turn per ring (low, eye level, high), with short
    climbs between rings, at ``fps``.

    ``azimuth_gap_deg`` > 0 leaves out a sector of that width (a side the operator never
    walks to, e.g. a limb beside a wall): each ring then sweeps the other ``360 - gap``
    degrees, turning back at the sector's edges (there and back, so the path stays
    continuous); the sector is the same on every ring."""
    jit = Jitter(rng, 7)
    az0 = float(rng.uniform(0, 2 * np.pi))
    direction = 1.0 if rng.random() < 0.5 else -1.0
    transition = 0.06  # fraction of the path spent climbing between rings
    span = 2 * np.pi - np.radians(azimuth_gap_deg)
    poses: list[Pose] = []
    for i in range(n_frames):
        u = i / max(n_frames - 1, 1)
        if azimuth_gap_deg > 0:
            x = 3.0 * u * (n_frames - 1) / n_frames
            sweep = x % 2.0 if x % 2.0 <= 1.0 else 2.0 - x % 2.0  # 0 -> 1 -> 0 -> 1 per ring
            az = az0 + direction * span * sweep
        else:
            az = az0 + direction * 2 * np.pi * 3.0 * u * (n_frames - 1) / n_frames
        level = 0.0
        for k in (1, 2):
            level += _smoothstep((u - k / 3.0 + transition / 2) / transition)
        lo, hi = math.floor(level), min(math.floor(level) + 1, 2)
        frac = level - lo
        elev = math.radians(RING_ELEVATIONS_DEG[lo] * (1 - frac) + RING_ELEVATIONS_DEG[hi] * frac)
        j = jit(i / fps)
        dist = distance_mm + 3.0 * jitter_mm * j[6]
        target = np.array([0.0, 0.0, aim_z_mm])
        centre = target + dist * np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az),
                                           math.sin(elev)])
        centre = centre + jitter_mm * j[:3]
        R0, _ = look_at(centre, target)
        dR = Rotation.from_rotvec(np.radians(jitter_deg) * j[3:6] * np.array([1.0, 1.0, 1.6])).as_matrix()
        R = dR @ R0
        poses.append(Pose(R=R, t=-R @ centre, ring=round(level)))
    return poses


def still_poses(rng: np.random.Generator, n_shots: int, distance_mm: float, aim_z_mm: float,
                jitter_mm: float = 15.0, jitter_deg: float = 2.5,
                azimuth_gap_deg: float = 0.0) -> list[Pose]:
    """Stills spread evenly over the three rings (a third each), with handheld scatter.

    ``azimuth_gap_deg`` > 0: every ring's shots spread over ``360 - gap`` degrees, starting
    at the first ring's start, so one sector of that width has no shot."""
    poses: list[Pose] = []
    per_ring = [n_shots // 3 + (1 if k < n_shots % 3 else 0) for k in range(3)]
    gap = np.radians(azimuth_gap_deg)
    start: float | None = None
    for ring, n in enumerate(per_ring):
        az0 = float(rng.uniform(0, 2 * np.pi))
        start = az0 if start is None else start
        for k in range(n):
            if gap > 0:  # the rings' shots interleave, none strays into the gap
                span = 2 * np.pi - gap
                az = start + float(np.clip(span * (k + (ring + 0.5) / 3) / max(n, 1)
                                           + rng.normal(0, 0.05), 0.0, span))
            else:
                az = az0 + 2 * np.pi * k / max(n, 1) + rng.normal(0, 0.05)
            elev = math.radians(RING_ELEVATIONS_DEG[ring] + rng.normal(0, 2.0))
            dist = distance_mm + rng.normal(0, 20.0)
            target = np.array([0.0, 0.0, aim_z_mm]) + rng.normal(0, 10.0, 3)
            centre = np.array([0.0, 0.0, aim_z_mm]) + dist * np.array(
                [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
            centre = centre + rng.normal(0, jitter_mm, 3)
            R0, _ = look_at(centre, target)
            dR = Rotation.from_rotvec(np.radians(jitter_deg) * rng.normal(0, 0.5, 3)).as_matrix()
            R = dR @ R0
            poses.append(Pose(R=R, t=-R @ centre, ring=ring))
    return poses


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) world points to (N, 2) OpenCV pixels."""
    cam = points @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:3]
