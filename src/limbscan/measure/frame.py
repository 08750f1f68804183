"""The axial frame of a limb mesh (see :mod:`limbscan.measure`)."""

from __future__ import annotations

from typing import Literal

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.measure.meshes import _boundary_vertices

Axis = Literal["base-normal", "principal"]
AXES: tuple[str, ...] = ("base-normal", "principal")


def _surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted centroid and covariance of the surface (triangle centroids)."""
    w = np.asarray(mesh.area_faces)
    c = np.asarray(mesh.triangles_center)
    centroid = (w[:, None] * c).sum(0) / w.sum()
    d = c - centroid
    cov = (w[:, None, None] * np.einsum("ni,nj->nij", d, d)).sum(0) / w.sum()
    return centroid, cov


def limb_frame(mesh: trimesh.Trimesh, axis: Axis = "base-normal") -> np.ndarray:
    """4x4 transform from mesh coordinates into the axial frame (:mod:`limbscan.measure`)."""
    if axis == "base-normal":
        return np.eye(4)
    if axis != "principal":
        raise InputError(f"unknown limb axis '{axis}'", f"use one of {', '.join(AXES)}")
    centroid, cov = _surface_moments(mesh)
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    ez, ex = evecs[:, order[0]], evecs[:, order[1]]
    proj = (mesh.vertices - centroid) @ ez
    lo, hi = float(proj.min()), float(proj.max())
    # Proximal end: where the open rim is, else the wider end.
    boundary = _boundary_vertices(mesh)
    if len(boundary):
        rim = float(np.mean(proj[boundary]))
        proximal_low = rim < 0.5 * (lo + hi)
    else:
        radial = np.linalg.norm((mesh.vertices - centroid) - np.outer(proj, ez), axis=1)
        band = 0.15 * (hi - lo)
        low_w = float(np.mean(radial[proj <= lo + band]))
        high_w = float(np.mean(radial[proj >= hi - band]))
        proximal_low = low_w >= high_w
    if not proximal_low:
        ez, ex = -ez, -ex
    ey = np.cross(ez, ex)
    R = np.stack([ex, ey, ez])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centroid
    zmin = float(((mesh.vertices @ R.T) + T[:3, 3])[:, 2].min())
    T[2, 3] -= zmin
    return T


def _to_frame(mesh: trimesh.Trimesh, T: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    if not np.allclose(T, np.eye(4)):
        out.apply_transform(T)
    return out
