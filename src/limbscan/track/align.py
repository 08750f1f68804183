"""Rigid alignment of a scan onto the reference scan on the stable proximal region.

Two modes (``--align``):

``plane`` (the default for meshes in the marker frame, ``--axis base-normal``)
    The marker plane fixes z and the tilt of every scan, so only the limb's place on the
    base is fitted: a shift in x and y and a rotation about z. The reference's proximal
    band is fitted onto the scan's surface by point-to-plane Gauss-Newton on those three
    parameters (closest points on the scan's triangles), from the best of a coarse search
    of rotations within ±30°. Growth about the limb axis does not bias these three (it is
    symmetric about the axis), so a uniform radial growth is measured exactly.

``full`` (the default for ``--axis principal``)
    Six degrees of freedom. The reference's proximal band is registered onto the *whole*
    scan (:func:`limbscan.validation.registration.register`: multi-scale point-to-plane
    ICP from the identity, and from FPFH + RANSAC when that fits poorly); the inverse of
    that transform maps the scan onto the reference. Registering the band onto the whole
    scan, not the scan's band onto the reference, gives every band point its true partner
    whatever the scan's pose: no crop of the moving scan biases the fit.

The band is the reference's surface from its lowest point up to ``cut + band_fraction *
ROI length`` in its axial frame. It is assumed not to change between visits (the bony
proximal part near the knee or the hip changes least); where it does, the alignment
absorbs part of the change. In ``full`` mode on a conical band a radial growth of the
band looks like a shift along the axis: a uniform +3 % growth of the tt-conical phantom
reads as -2.8 % (bench/track.json, ``full_uniform_limit``). ``plane`` mode has no such
confound.
"""

from __future__ import annotations

import numpy as np
import trimesh

from limbscan.validation.metrics import Surface
from limbscan.validation.registration import MIN_FITNESS, Registration, identity_registration, register

MIN_BAND_VERTICES = 200
MAX_POINTS = 20_000
"""Band points the in-plane fit uses (a random subset of larger bands)."""
INLIER_MM = 2.0
"""Band points farther than this from the scan are left out of the in-plane fit and of
its fitness."""
YAW_SEARCH_DEG = np.arange(-30.0, 30.1, 5.0)


def band_mesh(ref: trimesh.Trimesh, frame: np.ndarray, top_height_mm: float) -> trimesh.Trimesh:
    """The faces of ``ref`` whose vertices all lie at or below ``top_height_mm`` in the
    axial ``frame``."""
    z = trimesh.transform_points(ref.vertices, frame)[:, 2]
    keep = (z[ref.faces] <= top_height_mm).all(axis=1)
    band = trimesh.Trimesh(ref.vertices, ref.faces[keep], process=False)
    band.remove_unreferenced_vertices()
    return band


def align_to_band(mesh: trimesh.Trimesh, band: trimesh.Trimesh, seed: int = 0,
                  good_rmse_mm: float = 0.5) -> Registration:
    """The rigid transform that maps ``mesh`` onto the reference whose proximal ``band``
    is given; its fitness is the fraction of band points that found the scan.

    The identity start (ICP only) is tried first; FPFH + RANSAC is tried too only when
    that fit is poor (not converged, or RMSE above ``good_rmse_mm``), and wins only when
    clearly better. A nearly symmetric band (a round or elliptical limb) fits equally
    well turned about its axis; the smallest motion that fits is the one meant."""
    if len(band.vertices) < MIN_BAND_VERTICES:
        return identity_registration()
    r = register(band, mesh, seed=seed, coarse=False)
    if not r.converged or r.inlier_rmse_mm > good_rmse_mm:
        other = register(band, mesh, seed=seed, coarse=True)
        if other.converged and (not r.converged or other.inlier_rmse_mm < 0.8 * r.inlier_rmse_mm):
            r = other
    warnings = [w.replace("test mesh", "scan") for w in r.warnings]
    return Registration(np.linalg.inv(r.transform), r.fitness, r.inlier_rmse_mm, r.max_distance_mm,
                        r.coarse, r.coarse_fitness, r.converged, warnings, r.reverse_fitness)


def _yaw(theta: float, tx: float, ty: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (tx, ty)
    return T


def align_in_plane(mesh: trimesh.Trimesh, band: trimesh.Trimesh, seed: int = 0,
                   iterations: int = 60) -> Registration:
    """The shift in x, y and the rotation about z (marker frame) that map ``mesh`` onto
    the reference whose proximal ``band`` is given (see the module's notes)."""
    if len(band.vertices) < MIN_BAND_VERTICES:
        return identity_registration()
    pts = np.asarray(band.vertices, dtype=np.float64)
    if len(pts) > MAX_POINTS:
        pts = pts[np.random.default_rng(seed).choice(len(pts), MAX_POINTS, replace=False)]
    origin = np.asarray(band.centroid)
    surface = Surface(mesh, origin)
    face_normals = np.asarray(mesh.face_normals)
    centre = np.array([origin[0], origin[1], 0.0])

    def pairs(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        moved = trimesh.transform_points(pts, T)
        ans = surface.scene.compute_closest_points(surface._local(moved))
        q = ans["points"].numpy().astype(np.float64) + origin
        n = face_normals[ans["primitive_ids"].numpy().astype(np.int64)]
        return moved, q, n

    def about_centre(theta: float, tx: float, ty: float) -> np.ndarray:
        C = np.eye(4)
        C[:3, 3] = -centre
        return np.linalg.inv(C) @ _yaw(theta, tx, ty) @ C

    costs = []
    for deg in YAW_SEARCH_DEG:
        moved, q, _ = pairs(about_centre(np.radians(deg), 0.0, 0.0))
        costs.append(float(np.median(np.linalg.norm(moved - q, axis=1))))
    T = about_centre(np.radians(float(YAW_SEARCH_DEG[int(np.argmin(costs))])), 0.0, 0.0)
    for _ in range(iterations):
        moved, q, n = pairs(T)
        r = np.einsum("ij,ij->i", n, moved - q)
        dist = np.linalg.norm(moved - q, axis=1)
        use = dist <= max(INLIER_MM, 3.0 * float(np.median(dist)))
        p = moved[use] - centre
        J = np.stack([n[use, 1] * p[:, 0] - n[use, 0] * p[:, 1], n[use, 0], n[use, 1]], axis=1)
        step = np.linalg.lstsq(J, -r[use], rcond=None)[0]
        T = about_centre(*step) @ T
        if abs(step[0]) < 1e-9 and np.hypot(step[1], step[2]) < 1e-7:
            break
    moved, q, _ = pairs(T)
    dist = np.linalg.norm(moved - q, axis=1)
    inl = dist <= INLIER_MM
    fitness = float(inl.mean())
    rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("nan")
    converged = fitness >= MIN_FITNESS
    warnings = [] if converged else [
        f"in-plane alignment did not converge: only {100 * fitness:.0f}% of the reference's "
        f"proximal band lies within {INLIER_MM:g} mm of the scan -- check that the scans show "
        "the same limb in the marker frame, or use --align full"]
    return Registration(np.linalg.inv(T), fitness, rmse, INLIER_MM, "in-plane", fitness,
                        converged, warnings, fitness)
