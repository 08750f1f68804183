"""The test scenes of :mod:`limbscan.synth.scenes` and their camera placement."""

from __future__ import annotations

import numpy as np

from limbscan.synth.cameras import look_at
from limbscan.synth.scenes.raycast import CY, FX, HEIGHT, WIDTH, Scene, base_mesh, limb_mesh


def test_look_at_opencv_axes() -> None:
    """x_cam = R X + t with x right (level), y down, z towards the target; looking along the
    up vector falls back to world y for the image's x axis."""
    centre, target = np.array([300.0, -200.0, 250.0]), np.array([5.0, 10.0, 60.0])
    R, t = look_at(centre, target)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R @ centre + t, 0.0, atol=1e-9)
    cam = R @ target + t
    np.testing.assert_allclose(cam[:2], 0.0, atol=1e-9)
    assert cam[2] > 0
    assert abs(R[0, 2]) < 1e-12 and R[1, 2] < 0  # level horizon, world up is image up
    R, t = look_at(np.array([0.0, 0.0, 300.0]), np.zeros(3))
    np.testing.assert_allclose(R, [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], atol=1e-12)


def test_render_projects_consistently() -> None:
    """The mask edge of the limb seen from the side matches its projected silhouette."""
    scene = Scene(limb_mesh(), base_mesh(radius=60.0))
    R, t = look_at(np.array([400.0, 0.0, 75.0]), np.array([0.0, 0.0, 75.0]))
    img, msk = scene.render(R, t)
    assert img.shape == (HEIGHT, WIDTH) and msk.dtype == np.uint8
    # the limb's widest radius (45 mm at z=0) sits 400 mm away: projected half-width in px
    row = msk[int(CY)]
    cols = np.flatnonzero(row)
    half = (cols.max() - cols.min() + 1) / 2.0
    expected = FX * 45.0 * (1 - 0.25 * 0.5) / np.sqrt(400.0**2 - (45.0 * 0.875) ** 2)
    assert abs(half - expected) < 2.0
    assert img[msk > 0].std() > 20  # textured
