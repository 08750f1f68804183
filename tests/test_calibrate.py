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
from limbscan.inputs import CameraIntrinsics, load_camera
from limbscan.synth.cameras import look_at
from limbscan.synth.imperfections import DistortionMap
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


def close_distorted_views(spec: CharucoSpec, camera: CameraIntrinsics, n: int, folder: Path,
                          distance_mm: tuple[float, float], seed: int = 0) -> None:
    """``n`` views of a ChArUco board that fills more than the frame (tilted up to 35
    degrees, rolled, aimed anywhere on the board), through ``camera``'s radial distortion."""
    d = charuco_sheet(spec, page=(spec.squares_x * spec.square_mm + 20, spec.squares_y * spec.square_mm + 40))
    tex, A = plane_texture(d, 12.0)
    dmap = DistortionMap(camera)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    half = np.array([spec.squares_x, spec.squares_y]) * spec.square_mm / 2
    for k in range(n):
        aim = rng.uniform(-0.6, 0.6, 2) * half  # the plane's origin is the page centre
        target = np.array([aim[0], aim[1], 0.0])
        el, az = np.deg2rad(rng.uniform(55, 90)), rng.uniform(0, 2 * np.pi)
        C = target + rng.uniform(*distance_mm) * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                                          np.sin(el)])
        R, t = look_at(C, target, up=(0.0, 1.0, 0.0))
        roll = Rotation.from_euler("z", rng.uniform(-30, 30), degrees=True).as_matrix()
        canvas = render_view(tex, A, dmap.canvas_K, roll @ R, roll @ t, dmap.canvas_width, dmap.canvas_height)
        img = dmap.apply(canvas.astype(np.float32))
        img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.5, img.shape)
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), np.clip(img, 0, 255).astype(np.uint8))


def test_calibration_on_a_board_larger_than_the_frame_with_strong_distortion(tmp_path: Path) -> None:
    """A real-board case: a 20x16 ChArUco of 12 mm squares filmed so close that each view
    holds about a quarter of it, through k1 = -0.35 (the old 30 %-of-the-board rule
    rejected every such view)."""
    spec = CharucoSpec(20, 16, 12.0, 9.0, "DICT_4X4_250")
    true = CameraIntrinsics("OPENCV", W, H, 700.0, 705.0, 403.2, 297.6, -0.35, 0.12, 0.0, 0.0, 0.0)
    views = tmp_path / "views"
    close_distorted_views(spec, true, 24, views, distance_mm=(95.0, 125.0))
    board = BoardSpec("charuco", 20, 16, 12.0, 9.0, "DICT_4X4_250")
    result = calibrate(views, board)
    assert len(result.per_view_px) >= 20, result.rejected
    fractions = [n / board.n_corners for n in result.corners_per_view.values()]
    assert max(fractions) < 0.45  # every view shows only part of the board
    cam = result.camera
    assert abs(cam.fx / true.fx - 1) < 0.001 and abs(cam.fy / true.fy - 1) < 0.001
    assert abs(cam.k1 - true.k1) < 0.02
    assert result.rms_px < 0.5


def test_too_few_corners_is_a_clear_error(tmp_path: Path) -> None:
    spec = CharucoSpec(20, 16, 12.0, 9.0, "DICT_4X4_250")
    true = CameraIntrinsics("OPENCV", W, H, 700.0, 705.0, 403.2, 297.6, -0.35, 0.12, 0.0, 0.0, 0.0)
    views = tmp_path / "views"
    close_distorted_views(spec, true, 4, views, distance_mm=(95.0, 125.0))
    with pytest.raises(StageError, match=r"usable in only 0 of 4 views .*4 too few corners") as e:
        calibrate(views, BoardSpec("charuco", 20, 16, 12.0, 9.0, "DICT_4X4_250"), min_views=3,
                  min_corners=500)
    assert "--min-corners" in e.value.one_line()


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
    with pytest.raises(StageError, match=r"usable in only 0 of 3 views .*3 no board"):
        calibrate(views, BoardSpec())
    assert cli_main(["calibrate", str(views), "--out", str(tmp_path / "c.yaml")]) != 0
    assert not (tmp_path / "c.yaml").exists()


def test_help_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ("calibrate", "targets"):
        with pytest.raises(SystemExit) as e:
            cli_main([cmd, "--help"])
        assert e.value.code == 0
    assert "--square-mm" in capsys.readouterr().out
