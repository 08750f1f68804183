"""The local surface model of the keypoint refinement (`limbscan.sfm.keypoints`).

The refinement itself runs on the rendered sfm scene in tests/test_sfm.py."""

from __future__ import annotations

import numpy as np

from limbscan.sfm.keypoints import local_surfaces


def _cylinder_patch(radius: float = 50.0) -> np.ndarray:
    th = np.linspace(-0.3, 0.3, 15)
    z = np.linspace(-10.0, 10.0, 15)
    T, Z = np.meshgrid(th, z)
    return np.stack([radius * np.cos(T), radius * np.sin(T), Z], axis=-1).reshape(-1, 3)


def test_local_surface_follows_a_cylinder() -> None:
    """Points on a 50 mm cylinder: the normal is radial, the height term across the axis
    is -1 / (2 r) and along it 0, and rays meet the surface on the cylinder."""
    pts = _cylinder_patch()
    k = len(pts) // 2  # the point at angle 0, z = 0: (50, 0, 0)
    s = local_surfaces(pts, 12.0)[k]
    assert abs(abs(s.n[0]) - 1.0) < 1e-6
    across = s.c[0] if abs(s.u[1]) > 0.9 else s.c[2]  # the axis that runs around the cylinder
    along = s.c[2] if abs(s.u[1]) > 0.9 else s.c[0]
    assert abs(abs(across) - 1.0 / 100.0) < 5e-4 and abs(along) < 5e-4
    origin = np.array([300.0, 0.0, 0.0])
    dirs = np.array([[-1.0, 0.01, 0.0], [-1.0, 0.03, 0.02], [-1.0, -0.02, -0.01]])
    hit = s.intersect(origin, dirs)
    np.testing.assert_allclose(np.linalg.norm(hit[:, :2], axis=1), 50.0, atol=0.01)
    plane = np.array([300.0, 0.0, 0.0]) + ((50.0 - 300.0) / dirs[:, 0])[:, None] * dirs
    assert np.max(np.abs(np.linalg.norm(plane[:, :2], axis=1) - 50.0)) > 0.05  # a plane would not


def test_isolated_points_have_no_surface() -> None:
    s = local_surfaces(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]), 5.0)
    assert all(np.all(np.isnan(x.n)) and not np.any(x.c) for x in s)
