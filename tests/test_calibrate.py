"""``limbscan calibrate`` on synthetic views of boards rendered with a known camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from limbscan.calibration import BoardSpec, calibrate, write_camera_yaml
from limbscan.cli import main as cli_main
from limbscan.errors import StageError
from limbscan.inputs import load_camera
from limbscan.synth.cameras import look_at
from limbscan.targets import CharucoSpec, Drawing, charuco_sheet, plane_texture, render_view

W, H = 800, 600
K_TRUE = np.array([[700.0, 0.0, 403.2], [0.0, 705.0, 297.6], [0.0, 0.0, 1.0]])


def board_views(drawing: Drawing, n: int, folder: Path, seed: int = 0, px_per_mm: float = 5.0) -> None:
    """``n`` views of a planar target: tilted up to 40 degrees, rolled, 380-520 mm away."""
    tex, A = plane_texture(drawing, px_per_mm)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        target = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), 0.0])
        el, az = np.deg2rad(rng.uniform(50, 85)), rng.uniform(0, 2 * np.pi)
        C = target + rng.uniform(380, 520) * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                                       np.sin(el)])
        R, t = look_at(C, target, up=(0.0, 1.0, 0.0))
        roll = Rotation.from_euler("z", rng.uniform(-25, 25), degrees=True).as_matrix()
        img = render_view(tex, A, K_TRUE, roll @ R, roll @ t, W, H).astype(np.float32)
        img = cv2.GaussianBlur(img, (0, 0), 0.5) + rng.normal(0, 1.5, img.shape)
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), np.clip(img, 0, 255).astype(np.uint8))


def checkerboard(nx: int, ny: int, square: float) -> Drawing:
    d = Drawing(nx * square + 40, ny * square + 40)
    for r in range(ny):
        for c in range(nx):
            if (r + c) % 2 == 0:
                d.rects.append((20 + c * square, 20 + r * square, square, square, "black"))
    return d


def test_charuco_calibration_recovers_intrinsics(tmp_path: Path) -> None:
    views = tmp_path / "views"
    board_views(charuco_sheet(CharucoSpec()), 22, views)
    out = tmp_path / "camera.yaml"
    write_camera_yaml(out, calibrate(views, BoardSpec()), BoardSpec(), views)
    cam = load_camera(out)  # the file the pipeline reads
    assert cam.model == "OPENCV" and (cam.width, cam.height) == (W, H)
    assert abs(cam.fx / K_TRUE[0, 0] - 1) < 0.002
    assert abs(cam.fy / K_TRUE[1, 1] - 1) < 0.002
    assert abs(cam.cx - K_TRUE[0, 2]) < 1.0
    assert abs(cam.cy - K_TRUE[1, 2]) < 1.0
    assert abs(cam.k1) < 0.02 and abs(cam.k2) < 0.05
    assert "RMS reprojection error" in out.read_text()


def test_checkerboard_calibration_and_blurred_view_rejected(tmp_path: Path) -> None:
    views = tmp_path / "views"
    board_views(checkerboard(8, 6, 25.0), 14, views, seed=3)
    blurred = cv2.GaussianBlur(cv2.imread(str(views / "view_00.png"), cv2.IMREAD_GRAYSCALE), (0, 0), 6)
    cv2.imwrite(str(views / "view_99_blurred.png"), blurred)
    result = calibrate(views, BoardSpec("checkerboard", 8, 6, 25.0), model="PINHOLE")
    assert "view_99_blurred.png" in result.rejected
    assert len(result.per_view_px) >= 12
    assert abs(result.camera.fx / K_TRUE[0, 0] - 1) < 0.003
    assert abs(result.camera.cx - K_TRUE[0, 2]) < 1.5
    assert result.rms_px < 0.3


def test_calibration_without_a_board_fails(tmp_path: Path) -> None:
    views = tmp_path / "views"
    views.mkdir()
    for k in range(3):
        cv2.imwrite(str(views / f"blank_{k}.png"), np.full((H, W), 128, np.uint8))
    with pytest.raises(StageError, match="usable in only 0 views"):
        calibrate(views, BoardSpec())
    assert cli_main(["calibrate", str(views), "--out", str(tmp_path / "c.yaml")]) != 0
    assert not (tmp_path / "c.yaml").exists()


def test_help_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ("calibrate", "targets"):
        with pytest.raises(SystemExit) as e:
            cli_main([cmd, "--help"])
        assert e.value.code == 0
    assert "--square-mm" in capsys.readouterr().out
