"""``limbscan check``: acquisition QA before the run, and the same section from a work folder.

Fast tests use one orbit of the drawn scene (:mod:`limbscan.synth.scenes.drawn`) cut into
captures that pass, skip a side or are blurred; the slow ones use ``limbscan synth`` ci
renders: a good capture, one with a 90 degree azimuth gap and a defocused one."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from limbscan.check import OK, RETAKE, check_scan, work_section
from limbscan.check.analyse import envelope, runs, widest_gap
from limbscan.check.detect import edge_sigma, edge_stats, full_frame_blur
from limbscan.check.plot import plot_check
from limbscan.cli import main
from limbscan.commands.check import RETAKE_EXIT
from limbscan.pipeline import prepare, run_scan
from limbscan.synth.cameras import look_at
from limbscan.synth.scenes.drawn import (
    ORBIT_TARGET,
    Scene,
    SceneRenderer,
    camera_yaml_text,
    motion_blur,
    orbit_centre,
    scan_yaml_text,
    write_video,
)

SCENE = Scene(width=640, height=480, focal=560.0)
STEP_DEG = 5.0
FPS = 10.0


# --------------------------------------------------------------------------- unit figures


def test_widest_gap_wraps_around_zero() -> None:
    width, start, end = widest_gap(np.array([10.0, 100.0, 200.0, 300.0]))
    assert width == pytest.approx(100.0)
    assert (start, end) == (100.0, 200.0)
    width, start, end = widest_gap(np.array([350.0, 20.0, 40.0]))
    assert width == pytest.approx(310.0) and (start, end) == (40.0, 350.0)
    assert widest_gap(np.array([]))[0] == 360.0


def test_runs_and_envelope() -> None:
    assert runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 2), (4, 4)]
    scores = np.r_[np.full(50, 100.0), np.full(50, 10.0)]
    env = envelope(scores, 11)
    assert env[0] == pytest.approx(100.0) and env[-1] == pytest.approx(10.0)


def _square_image(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """A black 60 px square (6 cells of 10 px) on white, blurred by ``sigma`` px."""
    img = np.full((120, 120), 240.0, np.float32)
    img[30:90, 30:90] = 15.0
    img[50:70, 50:70] = 240.0          # a white data cell inside the border
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    quad = np.array([[29.5, 29.5], [89.5, 29.5], [89.5, 89.5], [29.5, 89.5]])
    return img.astype(np.uint8), quad


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.5, 2.5, 4.0])
def test_edge_blur_measures_a_gaussian_edge(sigma: float) -> None:
    img, quad = _square_image(sigma)
    edges, cell = edge_stats(img, [quad], 6)
    assert cell == pytest.approx(10.0)
    assert edges is not None
    # the ink ratio of the capture: the sharp print's black over its white
    assert edge_sigma(edges, 15.0 / 240.0) == pytest.approx(sigma, rel=0.1, abs=0.1)


def test_full_frame_blur_takes_the_downscale_out() -> None:
    assert full_frame_blur(0.5, 1.0) == pytest.approx(0.5)
    # a sharp 1 px full-frame edge, downscaled twice: sqrt(0.5^2 + box) -> back to 1 px
    box = (1 - 1 / 4) / 12
    assert full_frame_blur(float(np.sqrt(0.25 + box)), 2.0) == pytest.approx(1.0)
    assert full_frame_blur(None, 2.0) is None


@pytest.mark.parametrize("kind", ["video", "stills"])
def test_synth_paths_leave_out_a_sector(kind: str) -> None:
    from limbscan.synth.phantoms import get_phantom
    from limbscan.synth.scan import plan_frames, preset_config

    phantom = get_phantom("tt-conical")
    preset = "ci" if kind == "video" else "photo"
    default, _ = plan_frames(preset_config(preset), phantom, 0)
    same, _ = plan_frames(preset_config(preset, azimuth_gap_deg=0.0), phantom, 0)
    assert all(np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t)
               for a, b in zip(default, same, strict=True))
    gapped, _ = plan_frames(preset_config(preset, azimuth_gap_deg=90.0), phantom, 0)
    centres = np.array([r.pose.centre for r in gapped])
    width, _, _ = widest_gap(np.degrees(np.arctan2(centres[:, 1], centres[:, 0])))
    assert 88.0 <= width <= 100.0
    c = np.array([r.pose.centre for r in default])
    assert widest_gap(np.degrees(np.arctan2(c[:, 1], c[:, 0])))[0] < 25.0


# --------------------------------------------------------------------------- drawn captures


@pytest.fixture(scope="module")
def orbit_frames() -> list[tuple[float, np.ndarray]]:
    """One ring around the drawn scene, a view every 5 degrees (azimuth, image)."""
    r = SceneRenderer(SCENE)
    # the red distractor box stands outside the orbit, so behind some cameras, which the drawn
    # renderer neither clips nor hides behind the board: it goes far below the ground
    r.box = r.box + np.array([-700.0, 650.0, -5000.0])
    out = []
    for az in np.arange(0.0, 360.0, STEP_DEG):
        R, t = look_at(orbit_centre(float(az), 30.0, 750.0), np.asarray(ORBIT_TARGET))
        out.append((float(az), r.render(R, t)[0]))
    return out


def _video_scan(root: Path, frames: list[np.ndarray]) -> Path:
    root.mkdir(parents=True)
    (root / "camera.yaml").write_text(camera_yaml_text(SCENE))
    (root / "scan.yaml").write_text(scan_yaml_text(SCENE))
    write_video(root / "video.mp4", frames, FPS, (SCENE.width, SCENE.height))
    return root


@pytest.fixture(scope="module")
def drawn(tmp_path_factory: pytest.TempPathFactory,
          orbit_frames: list[tuple[float, np.ndarray]]) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("check")
    every = [img for _, img in orbit_frames]
    photos = root / "photos" / "photos"
    photos.mkdir(parents=True)
    for k, img in enumerate(every[::3]):
        cv2.imwrite(str(photos / f"photo_{k:03d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    (root / "photos" / "camera.yaml").write_text(camera_yaml_text(SCENE))
    (root / "photos" / "scan.yaml").write_text(scan_yaml_text(SCENE))
    return {
        "good": _video_scan(root / "good", every),
        # the side from 270 to 360 degrees is never filmed
        "gap": _video_scan(root / "gap", [img for az, img in orbit_frames if az < 270.0]),
        # every frame smeared over 15 px
        "blurred": _video_scan(root / "blurred", [motion_blur(img, 15, 30.0 + 7.0 * k)
                                                  for k, img in enumerate(every)]),
        "photos": root / "photos",
    }


def _check(folder: Path) -> dict[str, object]:
    scan_input, config, _ = prepare(folder)
    return check_scan(scan_input, config)


def test_good_capture_passes(drawn: dict[str, Path]) -> None:
    section = _check(drawn["good"])
    assert section["verdict"] == OK, section["reasons"]
    cov = section["coverage"]
    assert cov["max_gap_deg"] <= 2.5 * STEP_DEG                   # a view every 5 degrees
    assert section["markers"]["posed_fraction"] >= 0.95
    el = cov["elevation_range_deg"]
    # the ring is 30 degrees above the body's middle (80 mm up), 750 mm away
    c = orbit_centre(0.0, 30.0, 750.0)
    true_el = np.degrees(np.arctan2(c[2], np.hypot(c[0], c[1])))
    assert el[0] == pytest.approx(true_el, abs=3.0) and el[1] == pytest.approx(true_el, abs=3.0)
    assert section["distance"]["median_mm"] == pytest.approx(np.linalg.norm(c), rel=0.06)


def test_capture_that_skips_a_side_is_retaken(drawn: dict[str, Path]) -> None:
    section = _check(drawn["gap"])
    assert section["verdict"] == RETAKE
    cov = section["coverage"]
    assert cov["max_gap_deg"] == pytest.approx(90.0 + STEP_DEG, abs=4.0)
    start, end = cov["gap_deg"]
    assert (start - 265.0 + 180) % 360 - 180 == pytest.approx(0.0, abs=4.0)
    assert (end - 0.0 + 180) % 360 - 180 == pytest.approx(0.0, abs=4.0)
    assert any("dense.pair_angle_max_deg" in r for r in section["reasons"])
    assert any("azimuth 265-0 deg" in a for a in section["advice"]), section["advice"]


def test_blurred_capture_is_retaken(drawn: dict[str, Path]) -> None:
    section = _check(drawn["blurred"])
    assert section["verdict"] == RETAKE
    blur = section["blur"]
    assert blur["defocused_fraction"] is None or blur["defocused_fraction"] > 0.5
    assert any("smeared" in r or "blurred" in r or "no sharp frame" in r
               for r in section["reasons"]), section["reasons"]


def test_photos_are_checked(drawn: dict[str, Path]) -> None:
    section = _check(drawn["photos"])
    assert section["source"]["kind"] == "stills"
    assert section["markers"]["frames_checked"] == 24
    assert section["coverage"]["max_gap_deg"] <= 3.5 * STEP_DEG
    assert section["verdict"] == OK, section["reasons"]


def test_cli_json_plot_and_exit_codes(drawn: dict[str, Path], tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    out_json, out_png = tmp_path / "c.json", tmp_path / "c.png"
    assert main(["check", str(drawn["gap"]), "--json", str(out_json), "--plot",
                 str(out_png)]) == RETAKE_EXIT
    printed = capsys.readouterr().out
    assert "verdict: RETAKE" in printed and "advice: film the side at azimuth" in printed
    doc = json.loads(out_json.read_text())
    assert doc["verdict"] == RETAKE and len(doc["series"]["sharpness"]) == 54
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["check", str(drawn["good"])]) == 0
    assert "verdict: OK" in capsys.readouterr().out


def test_cli_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   drawn: dict[str, Path]) -> None:
    assert main(["check", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["check", str(empty)]) == 2
    assert "holds no video" in capsys.readouterr().err
    assert main(["check", str(drawn["good"]), "--json", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_plot_of_a_section(drawn: dict[str, Path]) -> None:
    png = plot_check(_check(drawn["blurred"]))
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[1] > 800 and img.std() > 10


def test_work_folder_section_matches_the_check(drawn: dict[str, Path], tmp_path: Path) -> None:
    # the drawn scene's texture-mapped markers fit no map within the stage's 0.1 mm planarity
    result = run_scan(drawn["good"], tmp_path / "work", to="markers",
                      overrides={"markers": {"max_planarity_rms_mm": 0.0}})
    section = work_section(result.folder, result.config)
    assert section is not None and section["origin"] == "work folder"
    assert section["verdict"] == OK, section["reasons"]
    assert section["coverage"]["views"] >= 20
    assert section["coverage"]["max_gap_deg"] <= 30.0
    assert section["markers"]["posed_fraction"] == 1.0
    # before stage C there is no section
    assert work_section(run_scan(drawn["gap"], tmp_path / "w2", to="frames").folder) is None


# --------------------------------------------------------------------------- synth renders


@pytest.fixture(scope="module")
def synth_capture(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """A tt-conical ci render (960x540, 7 s) with synth overrides, rendered once (kept in
    ``LIMBSCAN_TEST_CACHE`` when set, as the ``synth_scan`` fixture keeps its own)."""
    cache_env = os.environ.get("LIMBSCAN_TEST_CACHE")
    cache = Path(cache_env) if cache_env else tmp_path_factory.mktemp("check-synth")

    def make(name: str, **overrides: float) -> Path:
        from limbscan.inputs import InputFolder
        from limbscan.synth import synthesize

        out = cache / f"check-tt-conical-ci-0-{name}"
        if not InputFolder(out).has_ground_truth():
            synthesize("tt-conical", out, preset="ci", seed=0, **overrides)
        return out

    return make


def _true_azimuths(folder: Path) -> np.ndarray:
    from limbscan.inputs import InputFolder

    frames = InputFolder(folder).load_truth_cameras()["frames"]
    c = np.array([-np.asarray(f["R"]).T @ np.asarray(f["t"]) for f in frames])
    return np.degrees(np.arctan2(c[:, 1], c[:, 0])) % 360.0


@pytest.mark.slow
def test_synth_good_capture_passes(synth_scan: Callable[..., Path]) -> None:
    section = _check(synth_scan("tt-conical", "ci", 0))
    assert section["verdict"] == OK, section["reasons"]
    assert section["coverage"]["max_gap_deg"] < 15.0
    assert {b["band"] for b in section["coverage"]["bands"] if b["views"] > 10} == {
        "low", "eye level", "high"}


@pytest.mark.slow
def test_synth_capture_with_an_azimuth_gap_is_retaken(synth_capture: Callable[..., Path]) -> None:
    folder = synth_capture("gap90", azimuth_gap_deg=90.0)
    section = _check(folder)
    assert section["verdict"] == RETAKE
    true_width, true_start, _ = widest_gap(_true_azimuths(folder))
    cov = section["coverage"]
    assert cov["max_gap_deg"] == pytest.approx(true_width, abs=6.0)
    assert (cov["gap_deg"][0] - true_start + 180) % 360 - 180 == pytest.approx(0.0, abs=6.0)


@pytest.mark.slow
def test_synth_defocused_capture_is_retaken(synth_capture: Callable[..., Path]) -> None:
    section = _check(synth_capture("lens2.5", lens_blur_px=2.5))
    assert section["verdict"] == RETAKE
    assert section["blur"]["median_edge_blur_px"] > 1.5
    assert any("out of focus" in r for r in section["reasons"]), section["reasons"]
