"""Synthetic series for testing ``limbscan track``: a phantom's exact ground-truth mesh
(:func:`limbscan.synth.phantoms.get_phantom`) grown radially about the limb axis by known
amounts, given a local bulge, or moved by a small rigid motion.

Radial growth keeps z: a point at radius r about the axis (the z axis of the marker
frame) moves to ``r * (1 + a * w(z))``. ``w = 1`` everywhere is a uniform radial
scaling (the volume grows by ``(1 + a)^2``); the default profile keeps the proximal
part fixed (``w = 0`` below ``stable_mm``) and rises smoothly to 1 at the distal end,
as residual limbs change most distally and as the alignment on the proximal band
assumes. ``a`` is solved so that the volume grows by the requested percentage."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.optimize import brentq


def _profile(z: np.ndarray, stable_mm: float | None, top_mm: float) -> np.ndarray:
    if stable_mm is None:
        return np.ones_like(z)
    u = np.clip((z - stable_mm) / (top_mm - stable_mm), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def grow_radially(mesh: trimesh.Trimesh, a: float, stable_mm: float | None = None) -> trimesh.Trimesh:
    """``mesh`` with every radius about the z axis multiplied by ``1 + a * w(z)``."""
    v = np.array(mesh.vertices, dtype=np.float64)
    f = 1.0 + a * _profile(v[:, 2], stable_mm, float(v[:, 2].max()))
    v[:, :2] *= f[:, None]
    return trimesh.Trimesh(v, mesh.faces.copy(), process=False)


def grow_by_volume(mesh: trimesh.Trimesh, percent: float, stable_mm: float | None = None,
                   of_volume_mm3: float | None = None) -> tuple[trimesh.Trimesh, float]:
    """Radial growth that adds ``percent`` % of ``of_volume_mm3`` (default: the closed
    mesh's volume) to the volume; returns the mesh and ``a``. With ``stable_mm`` above an
    ROI cut the whole growth lies inside the ROI, so passing the ROI's volume gives an
    exact ROI change."""
    if percent == 0:
        return mesh.copy(), 0.0
    v0 = float(mesh.volume)
    target = percent / 100.0 * (v0 if of_volume_mm3 is None else float(of_volume_mm3))

    def excess(a: float) -> float:
        return float(grow_radially(mesh, a, stable_mm).volume) - v0 - target

    a = brentq(excess, -0.5, 0.5, xtol=1e-12)
    return grow_radially(mesh, a, stable_mm), float(a)


def add_bulge(mesh: trimesh.Trimesh, height_mm: float, azimuth_deg: float, amplitude_mm: float = 2.0,
              sigma_mm: float = 8.0) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A Gaussian bump of ``amplitude_mm`` along the vertex normals, centred on the surface
    point at ``height_mm`` and ``azimuth_deg`` about the z axis; returns the mesh and the
    centre."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    phi = np.radians(azimuth_deg)
    ring = np.abs(v[:, 2] - height_mm) < 2.0
    az = np.arctan2(v[:, 1], v[:, 0])
    cand = np.flatnonzero(ring)
    centre = v[cand[np.argmin(np.abs(np.angle(np.exp(1j * (az[cand] - phi)))))]]
    d2 = np.sum((v - centre) ** 2, axis=1)
    bump = amplitude_mm * np.exp(-d2 / (2.0 * sigma_mm**2))
    out = v + bump[:, None] * np.asarray(mesh.vertex_normals)
    return trimesh.Trimesh(out, mesh.faces.copy(), process=False), centre


def rigid_motion(mesh: trimesh.Trimesh, angle_deg: float, axis: tuple[float, float, float],
                 shift_mm: tuple[float, float, float]) -> trimesh.Trimesh:
    """``mesh`` rotated by ``angle_deg`` about ``axis`` through its centroid, then shifted."""
    centre = np.asarray(mesh.centroid)
    T = trimesh.transformations.rotation_matrix(np.radians(angle_deg), axis, centre)
    T[:3, 3] += np.asarray(shift_mm, dtype=np.float64)
    out = mesh.copy()
    out.apply_transform(T)
    return out
