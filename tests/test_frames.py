"""Stage A `frames`: selection, rotation metadata, EXIF orientation, error paths."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from limbscan.cli import main
from limbscan.config import FramesConfig
from limbscan.frames.select import marker_frame_indices, select_frames, sharpness
from limbscan.inputs import InputFolder
from limbscan.pipeline import run_scan
from limbscan.scanfolder import ScanFolder
from limbscan.synth.scenes.drawn import (
    Scene,
    SceneRenderer,
    camera_yaml_text,
    motion_blur,
    orbit,
    scan_yaml_text,
    write_video,
)

SCENE = Scene(width=320, height=240, focal=300.0)
N_FRAMES = 60
FPS = 30.0
BLURRED = {i for i in range(N_FRAMES) if i % 4 == 1 or i % 9 == 0}


@pytest.fixture(scope="module")
def source_frames() -> list[np.ndarray]:
    r = SceneRenderer(SCENE)
    return [r.render(R, t)[0] for R, t in orbit(N_FRAMES, turns=0.25)]


def _video_frames(frames: list[np.ndarray]) -> list[np.ndarray]:
    return [motion_blur(f, 11, 30.0 * i) if i in BLURRED else f for i, f in enumerate(frames)]


def _scan_folder(root: Path, camera: Scene = SCENE, config: str = "") -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "camera.yaml").write_text(camera_yaml_text(camera))
    (root / "scan.yaml").write_text(scan_yaml_text(SCENE) + (config or ""))
    return root


CONFIG = "config:\n  frames:\n    target_frames: 15\n    min_frames: 5\n    score_width: 320\n"


@pytest.fixture(scope="module")
def video_scan(tmp_path_factory: pytest.TempPathFactory, source_frames: list[np.ndarray]) -> Path:
    folder = _scan_folder(tmp_path_factory.mktemp("video") / "scan", config=CONFIG)
    write_video(folder / "video.mp4", _video_frames(source_frames), FPS,
                (SCENE.width, SCENE.height))
    return folder


def _frames(folder: Path, work: Path, config: Path | None = None) -> ScanFolder:
    """Stage A on ``folder`` into ``work``; the work folder."""
    return run_scan(folder, work, config=config, to="frames").folder


def _cli(folder: Path, work: Path) -> int:
    """`limbscan run FOLDER --work WORK --to frames`: its exit status (its error on stderr)."""
    return main(["run", str(folder), "--work", str(work), "--to", "frames"])


def _run_config(folder: Path, tmp_path: Path, config_yaml: str) -> ScanFolder:
    """Stage A on ``folder`` with a config file holding ``config_yaml``; the work folder."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text(config_yaml)
    return _frames(folder, tmp_path / "work", cfg)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(cv2.PSNR(a, b))


def test_select_frames_rejects_blurred_and_spreads() -> None:
    rng = np.random.default_rng(0)
    n = 300
    scores = 100 + 10 * rng.random(n)
    blurred = rng.random(n) < 0.3
    scores[blurred] = 15 + 5 * rng.random(int(blurred.sum()))
    cfg = FramesConfig(target_frames=20, window_s=1.0)
    kept, thr, reasons = select_frames(scores, 30.0, cfg)
    assert np.all(thr[blurred] > scores[blurred])
    assert 15 <= len(kept) <= 20
    assert not any(blurred[i] for i in kept)
    gaps = np.diff(kept)
    assert gaps.min() >= cfg.min_spacing * n / 20 - 1e-9
    assert all(reasons[i] == "selected" for i in kept)
    assert all(reasons[i] == "below the local sharpness threshold" for i in np.nonzero(blurred)[0])


def test_sharpness_orders_blur(source_frames: list[np.ndarray]) -> None:
    g = cv2.cvtColor(source_frames[0], cv2.COLOR_BGR2GRAY)
    assert sharpness(g) > 2 * sharpness(cv2.GaussianBlur(g, (0, 0), 2.0))


def test_video_selection_end_to_end(video_scan: Path, tmp_path: Path,
                                    source_frames: list[np.ndarray]) -> None:
    scan = _frames(video_scan, tmp_path / "work")
    report = json.loads(scan.frames_report.read_text())
    kept = report["selected_indices"]
    assert report["decoded"] == N_FRAMES
    assert 5 <= len(kept) <= 15
    files = sorted(p.name for p in scan.frames_dir.glob("*.png"))
    assert files == [f"frame_{i:06d}.png" for i in kept]
    # No blurred frame is kept when a sharp frame lies within its window (here: always).
    assert not set(kept) & BLURRED, f"blurred frames kept: {sorted(set(kept) & BLURRED)}"
    # Frames are the source frames (upright, full size) keyed by source index.
    img = cv2.imread(str(scan.frames_dir / files[0]))
    assert img.shape == (SCENE.height, SCENE.width, 3)
    assert _psnr(img, source_frames[kept[0]]) > 28
    cam = json.loads(scan.frames_camera.read_text())
    assert (cam["width"], cam["height"]) == (SCENE.width, SCENE.height)
    assert cam["fx"] == pytest.approx(SCENE.focal)
    assert scan.frames_plot.stat().st_size > 1000
    reasons = {f["reason"] for f in report["frames"]}
    assert "below the local sharpness threshold" in reasons


def test_marker_frame_indices_spread_over_the_rest() -> None:
    sharp = np.ones(100, bool)
    sharp[::7] = False
    kept = list(range(0, 100, 10))
    extra = marker_frame_indices(sharp, kept, 20)
    assert len(extra) == 20 and extra == sorted(set(extra))
    assert not set(extra) & set(kept) and all(sharp[i] for i in extra)
    assert extra[0] == 1 and extra[-1] == 99 and max(np.diff(extra)) <= 7  # evenly spread
    everything = marker_frame_indices(sharp, kept, 1000)
    assert len(everything) == int(sharp.sum()) - len([i for i in kept if sharp[i]])
    assert marker_frame_indices(sharp, kept, 0) == []


def test_marker_frames_are_written_apart(video_scan: Path, tmp_path: Path) -> None:
    scan = _run_config(video_scan, tmp_path, "frames:\n  marker_frames: 6\n")
    report = json.loads(scan.frames_report.read_text())
    extra, kept = report["marker_frame_indices"], report["selected_indices"]
    assert len(extra) == 6 and not set(extra) & set(kept) and not set(extra) & BLURRED
    files = sorted(p.name for p in scan.marker_frames_dir.glob("*.png"))
    assert files == [f"frame_{i:06d}.png" for i in extra]
    # the other stages see only the selected frames
    images = sorted(p.name for p in scan.frames_dir.glob("*.png"))
    assert images == [f"frame_{i:06d}.png" for i in kept]
    grey = cv2.imread(str(scan.marker_frames_dir / files[0]), cv2.IMREAD_UNCHANGED)
    assert grey.shape == (SCENE.height, SCENE.width)


def test_max_side_scales_frames_and_intrinsics(video_scan: Path, tmp_path: Path) -> None:
    scan = _run_config(video_scan, tmp_path, "frames:\n  max_side: 160\n")
    cam = json.loads(scan.frames_camera.read_text())
    assert (cam["width"], cam["height"]) == (160, 120)
    assert cam["fx"] == pytest.approx(SCENE.focal / 2)
    assert cam["cx"] == pytest.approx((SCENE.K[0, 2] + 0.5) / 2 - 0.5)
    img = cv2.imread(str(next(scan.frames_dir.glob("*.png"))))
    assert img.shape[:2] == (120, 160)


def test_rotated_video_is_upright(tmp_path: Path, source_frames: list[np.ndarray]) -> None:
    upright = Scene(width=SCENE.height, height=SCENE.width, focal=SCENE.focal)
    folder = _scan_folder(tmp_path / "rot", camera=upright, config=CONFIG)
    plain = tmp_path / "plain.mp4"
    write_video(plain, source_frames[:30], FPS, (SCENE.width, SCENE.height))
    # ffmpeg writes 'rotate=90' as a display matrix turning the frames 90 degrees
    # counter-clockwise (ffprobe: rotation 90), which ffmpeg applies when decoding.
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(plain), "-c", "copy",
                    "-metadata:s:v", "rotate=90", str(folder / "video.mp4")], check=True)
    scan = _frames(folder, tmp_path / "work")
    report = json.loads(scan.frames_report.read_text())
    assert report["rotation_deg"] == 90
    assert report["upright_size"] == [SCENE.height, SCENE.width]
    i = report["selected_indices"][0]
    img = cv2.imread(str(scan.frame_path(i)))
    assert img.shape == (SCENE.width, SCENE.height, 3)
    cw = cv2.rotate(source_frames[i], cv2.ROTATE_90_CLOCKWISE)
    ccw = cv2.rotate(source_frames[i], cv2.ROTATE_90_COUNTERCLOCKWISE)
    assert _psnr(img, ccw) > 28 > _psnr(img, cw)


def test_rotated_video_with_sensor_camera_is_an_error(tmp_path: Path, video_scan: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    folder = _scan_folder(tmp_path / "rot", config=CONFIG)  # camera.yaml 320x240
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(video_scan / "video.mp4"), "-c",
                    "copy", "-metadata:s:v", "rotate=90", str(folder / "video.mp4")], check=True)
    assert _cli(folder, tmp_path / "work") != 0
    err = capsys.readouterr().err
    assert "camera.yaml" in err and "240x320" in err and "fix:" in err


def test_stills_exif_orientation_and_blur(tmp_path: Path, source_frames: list[np.ndarray],
                                          caplog: pytest.LogCaptureFixture) -> None:
    from PIL import Image

    upright = Scene(width=SCENE.height, height=SCENE.width, focal=SCENE.focal)
    folder = _scan_folder(tmp_path / "stills", camera=upright,
                          config="config:\n  frames:\n    min_frames: 3\n")
    photos = folder / "photos"
    photos.mkdir()
    for k in range(6):
        src = source_frames[k * 5]
        if k == 2:
            src = cv2.GaussianBlur(src, (0, 0), 3.0)
        pil = Image.fromarray(cv2.cvtColor(src, cv2.COLOR_BGR2RGB))
        exif = Image.Exif()
        exif[0x0112] = 6  # stored landscape, to be shown rotated 90 degrees clockwise
        pil.save(photos / f"IMG_{k:04d}.jpg", quality=95, exif=exif)
    scan = _frames(folder, tmp_path / "work")
    report = json.loads(scan.frames_report.read_text())
    assert report["rejected"] == ["IMG_0002.jpg"]
    assert report["selected_indices"] == [0, 1, 3, 4, 5]
    img = cv2.imread(str(scan.frame_path(1)))
    assert img.shape == (SCENE.width, SCENE.height, 3)
    assert _psnr(img, cv2.rotate(source_frames[5], cv2.ROTATE_90_CLOCKWISE)) > 26
    assert any("IMG_0002.jpg" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- error paths


def _expect_error(folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                  *needles: str) -> str:
    code = _cli(folder, tmp_path / "work")
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    line = err[-1]
    assert line.startswith("limbscan: error:") and "fix:" in line, line
    for n in needles:
        assert n in line, line
    return line


def test_zero_length_video(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _scan_folder(tmp_path / "s")
    (folder / "video.mp4").write_bytes(b"")
    _expect_error(folder, tmp_path, capsys, "video.mp4", "empty")


def test_unreadable_video(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _scan_folder(tmp_path / "s")
    (folder / "video.mp4").write_bytes(np.random.default_rng(1).bytes(4096))
    _expect_error(folder, tmp_path, capsys, "video.mp4", "cannot be read")


def test_no_frames_decoded(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                           source_frames: list[np.ndarray]) -> None:
    folder = _scan_folder(tmp_path / "s")
    full = tmp_path / "full.mp4"
    write_video(full, source_frames[:10], FPS, (SCENE.width, SCENE.height),
                extra=["-movflags", "+faststart"])
    data = full.read_bytes()
    moov = data.find(b"moov")
    mdat = data.find(b"mdat")
    assert 0 < moov < mdat
    # Header intact, media data cut off: the container says 10 frames, none decodes.
    (folder / "video.mp4").write_bytes(data[:mdat + 64])
    _expect_error(folder, tmp_path, capsys, "video.mp4", "no frames")


def test_fewer_sharp_frames_than_min(video_scan: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "s"
    shutil.copytree(video_scan, folder)
    (folder / "scan.yaml").write_text(scan_yaml_text(SCENE) +
                                      "config:\n  frames:\n    min_frames: 40\n")
    _expect_error(folder, tmp_path, capsys, "video.mp4", "min_frames=40")


@pytest.mark.slow
def test_synth_scan_never_keeps_blurred_frames(synth_scan, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """On a real `limbscan synth` ci scan: no frame the generator blurred is kept while a
    sharp frame lies within its window."""
    folder = synth_scan("tt-conical", "ci", 0)
    cams = InputFolder(folder).load_truth_cameras()
    blurred = {f["index"] for f in cams["frames"] if f.get("blurred", False)}
    assert blurred, "the ci preset blurs some frames"
    scan = _frames(folder, tmp_path / "work")
    report = json.loads(scan.frames_report.read_text())
    kept, half = report["selected_indices"], report["window_frames"] // 2
    n = report["decoded"]
    bad = [i for i in kept if i in blurred
           and any(j not in blurred for j in range(max(0, i - half), min(n, i + half + 1)))]
    assert not bad
    assert len(kept) >= 20


def test_stream_frames_selects_many_frames(tmp_path: Path) -> None:
    """A selection of 150 of 300 frames (a 2-minute video's kept frames) decodes: a flat
    ffmpeg select sum of that many terms failed to parse."""
    from limbscan.frames.video import probe_video, stream_frames

    rng = np.random.default_rng(0)
    frames = [np.full((48, 64, 3), (i * 37) % 256, np.uint8) + rng.integers(0, 3, (48, 64, 3),
                                                                           dtype=np.uint8)
              for i in range(300)]
    write_video(tmp_path / "v.mp4", frames, FPS, (64, 48))
    wanted = list(range(1, 300, 2))
    got = [(i, img.shape) for i, img in stream_frames(probe_video(tmp_path / "v.mp4"),
                                                      select=wanted)]
    assert [i for i, _ in got] == wanted and all(s == (48, 64, 3) for _, s in got)
