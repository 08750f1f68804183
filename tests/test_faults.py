"""Fault injection: a corpus of bad inputs and failing environments, table-driven.

Every case runs the real command line in this process and must end with one line on
stderr (``limbscan: error: ... -- fix: ...``), the documented exit code, no traceback, the
input folder byte-identical and no half-written stage published. Exit codes (README):
2 input or config, 3 missing tool, 4 tool failed, 5 stage failed, 6 work folder busy,
7 file system, 70 internal error.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from limbscan.cli import main
from limbscan.runner import STAGE_NAMES
from limbscan.scanfolder import ScanFolder

CAMERA = "model: PINHOLE\nwidth: 640\nheight: 480\nfx: 500.0\nfy: 500.0\ncx: 319.5\ncy: 239.5\n"
SCAN = "markers: {dictionary: DICT_4X4_50, size_mm: 20}\nlimb: TT\nroi: {height_mm: 100}\n"
BOMB = "".join(f"{k}: &{k} [{', '.join(['*' + p] * 9 if p else ['lol'] * 9)}]\n"
               for p, k in zip(["", "a", "b", "c", "d", "e"], "abcdef", strict=True))


@dataclass(frozen=True)
class Case:
    name: str
    change: Callable[[Path], None]
    """Makes the scan folder (or the world around it) bad."""
    args: Callable[[Path, Path], list[str]]
    """The command line, from the scan folder and a scratch folder."""
    code: int
    match: str
    """A regex the one-line error must match."""
    tags: tuple[str, ...] = field(default=())


def _write(rel: str, text: str | bytes) -> Callable[[Path], None]:
    def change(scan: Path) -> None:
        p = scan / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            p.unlink()
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
    return change


def _camera(**values: object) -> Callable[[Path], None]:
    lines = dict(line.split(": ", 1) for line in CAMERA.strip().splitlines())
    lines.update({k: str(v) for k, v in values.items()})
    return _write("camera.yaml", "".join(f"{k}: {v}\n" for k, v in lines.items()))


def _scan_yaml(text: str) -> Callable[[Path], None]:
    return _write("scan.yaml", SCAN + text)


def _remove(rel: str) -> Callable[[Path], None]:
    return lambda scan: (scan / rel).unlink()


def _link_outside(rel: str, content: str = CAMERA) -> Callable[[Path], None]:
    def change(scan: Path) -> None:
        target = scan.parent / f"outside-{rel.replace('/', '_')}"
        target.write_text(content)
        p = scan / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            p.unlink()
        p.symlink_to(target)
    return change


def _png_header(width: int, height: int) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    # a valid header and a few bytes of image data: decoding it would need 30 GB
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def _photos(scan: Path) -> None:
    (scan / "video.mp4").unlink()
    photos = scan / "photos"
    photos.mkdir()
    img = np.full((48, 64, 3), 128, np.uint8)
    import cv2

    for i in range(3):
        cv2.imwrite(str(photos / f"IMG_{i}.png"), img)


def _then(*changes: Callable[[Path], None]) -> Callable[[Path], None]:
    def change(scan: Path) -> None:
        for c in changes:
            c(scan)
    return change


def _noop(scan: Path) -> None:
    return None


def run(*extra: str) -> Callable[[Path, Path], list[str]]:
    return lambda scan, tmp: ["run", str(scan), "--work", str(tmp / "work"), *extra]


def cmd(*parts: str) -> Callable[[Path, Path], list[str]]:
    return lambda scan, tmp: [p.format(scan=scan, tmp=tmp) for p in parts]


CASES = [
    # --- camera.yaml
    Case("camera-missing", _remove("camera.yaml"), run(), 2, r"camera\.yaml is missing"),
    Case("camera-not-utf8", _write("camera.yaml", b"\xff\xfe\x00fx: 1\n"), run(), 2, "not UTF-8"),
    Case("camera-bad-yaml", _write("camera.yaml", "fx: [1\n"), run(), 2, r"invalid YAML.*line"),
    Case("camera-list", _write("camera.yaml", "- 1\n- 2\n"), run(), 2, "mapping at the top level"),
    Case("camera-unknown-key", _camera(focal=500), run(), 2, "unknown key 'focal'"),
    Case("camera-fx-nan", _camera(fx=".nan"), run(), 2, "'fx' must be a finite number"),
    Case("camera-fx-inf", _camera(fx=".inf"), run(), 2, "'fx' must be a finite number"),
    Case("camera-fx-negative", _camera(fx=-5), run(), 2, "focal lengths"),
    Case("camera-fx-text", _camera(fx="wide"), run(), 2, "'fx' must be a number"),
    Case("camera-width-zero", _camera(width=0), run(), 2, "positive image sizes"),
    Case("camera-width-huge", _camera(width=10**7), run(), 2, "is not a camera's"),
    Case("camera-fx-absurd", _camera(fx="1.0e+300"), run(), 2, "over 100 times"),
    Case("camera-cx-outside", _camera(cx=900), run(), 2, "principal point"),
    Case("camera-pinhole-k1", _camera(k1=-0.3), run(), 2, "model: OPENCV"),
    Case("camera-k1-absurd", _camera(model="OPENCV", k1=-1e9), run(), 2, "not a lens's"),
    Case("camera-model-bogus", _camera(model="FISHEYE"), run(), 2, "'model' must be one of"),
    Case("camera-huge", _write("camera.yaml", "# x\n" * 300_000), run(), 2, "too large"),
    Case("camera-alias-bomb", _write("camera.yaml", BOMB), run(), 2, "more than 10 aliases"),
    Case("camera-deep", _write("camera.yaml", "a: " + "[" * 100 + "]" * 100 + "\n"), run(), 2,
         "nested deeper"),
    Case("camera-link-outside", _link_outside("camera.yaml"), run(), 2, "outside the scan folder"),
    Case("camera-is-folder", _then(_remove("camera.yaml"), lambda s: (s / "camera.yaml").mkdir()),
         run(), 2, r"camera\.yaml is missing"),
    # --- scan.yaml
    Case("scan-bad-yaml", _write("scan.yaml", "roi: {height_mm: 1\n"), run(), 2, "invalid YAML"),
    Case("scan-unknown-key", _scan_yaml("patient: x\n"), run(), 2, "unknown key 'patient'"),
    Case("scan-marker-nan", _write("scan.yaml", "markers: {size_mm: .nan}\n"), run(), 2,
         r"markers\.size_mm' must be a finite"),
    Case("scan-marker-zero", _write("scan.yaml", "markers: {size_mm: 0}\n"), run(), 2,
         r"markers\.size_mm' must be between"),
    Case("scan-marker-huge", _write("scan.yaml", "markers: {size_mm: 10000}\n"), run(), 2,
         r"markers\.size_mm' must be between 1 and 500"),
    Case("scan-dictionary-bogus", _write("scan.yaml", "markers: {dictionary: DICT_9X9_7}\n"),
         run(), 2, "is not an ArUco dictionary"),
    Case("scan-dictionary-attr", _write("scan.yaml", "markers: {dictionary: ArucoDetector}\n"),
         run(), 2, "is not an ArUco dictionary"),
    Case("scan-roi-nan", _write("scan.yaml", "roi: {height_mm: .nan}\n"), run(), 2,
         r"roi\.height_mm' must be a finite"),
    Case("scan-roi-negative", _write("scan.yaml", "roi: {length_mm: -3}\n"), run(), 2,
         "must be positive"),
    Case("scan-roi-two", _write("scan.yaml", "roi: {length_mm: 3, height_mm: 4}\n"), run(), 2,
         "only one of"),
    Case("scan-limb-bogus", _write("scan.yaml", "limb: knee\n"), run(), 2, "'limb' must be one of"),
    Case("scan-repeat-negative", _write("scan.yaml", "repeat: -1\n"), run(), 2, "'repeat' must be"),
    Case("scan-preset-bogus", _write("scan.yaml", "preset: turbo\n"), run(), 2, "unknown preset"),
    Case("scan-config-unknown", _write("scan.yaml", "config: {dense: {voxels: 1}}\n"), run(), 2,
         r"dense\.voxels"),
    Case("scan-voxel-negative", _write("scan.yaml", "config: {dense: {voxel_mm: -1}}\n"), run(),
         2, r"dense\.voxel_mm' must be between"),
    Case("scan-iterations-negative", _write("scan.yaml", "config: {smooth: {iterations: -5}}\n"),
         run(), 2, r"smooth\.iterations' must be between"),
    Case("scan-quantile", _write("scan.yaml", "config: {frames: {window_quantile: 2}}\n"), run(),
         2, "window_quantile"),
    Case("scan-slices-zero", _write("scan.yaml", "config: {measure: {n_slices: 0}}\n"), run(), 2,
         r"measure\.n_slices"),
    Case("scan-threshold", _write("scan.yaml", "config: {masks: {threshold: 1.5}}\n"), run(), 2,
         r"masks\.threshold"),
    Case("scan-threads", _write("scan.yaml", "config: {runtime: {threads: -2}}\n"), run(), 2,
         r"runtime\.threads"),
    Case("scan-alias-bomb", _write("scan.yaml", BOMB), run(), 2, "aliases"),
    Case("scan-not-utf8", _write("scan.yaml", "notes: caf\xe9\n".encode("latin-1")), run(), 2,
         "not UTF-8"),
    Case("scan-link-outside", _link_outside("scan.yaml", SCAN), run(), 2, "outside the scan"),
    Case("scan-tag", _write("scan.yaml", "notes: !!python/object/apply:os.system [echo]\n"),
         run(), 2, "invalid YAML"),
    # --- media
    Case("media-none", _remove("video.mp4"), run(), 2, "holds no video"),
    Case("media-two-videos", _write("b.mov", b"\x00" * 64), run(), 2, "holds 2 videos"),
    Case("media-mixed", _write("IMG_1.jpg", b"\xff\xd8\xff" + b"\x00" * 64), run(), 2,
         "both a video"),
    Case("photo-huge-header", _then(_photos, _write("photos/IMG_9.png", _png_header(100000, 100000))),
         run(), 2, "claims more than 200 MP"),
    Case("photo-wide-header", _then(_photos, _write("photos/IMG_9.png", _png_header(40000, 300))),
         run(), 2, "claims 40000x300"),
    Case("photo-corrupt", _then(_photos, _write("photos/IMG_8.png", b"\x89PNG\r\n\x1a\n garbage")),
         run(), 2, "cannot be read as an image"),
    Case("photo-link-outside", _then(_photos, _link_outside("photos/IMG_7.png")), run(), 2,
         "outside the scan folder"),
    Case("video-garbage", _noop, run(), 2, r"video\.mp4"),
    # --- command line
    Case("from-bogus", _noop, run("--from", "mesh"), 2, "invalid choice|unknown stage"),
    Case("only-and-from", _noop, run("--only", "sfm", "--from", "sfm"), 2, "cannot be combined"),
    Case("from-after-to", _noop, run("--from", "dense", "--to", "frames"), 2, "comes after"),
    Case("from-not-run", _noop, run("--from", "sfm"), 5, "has not been run yet"),
    Case("config-missing", _noop, run("--config", "/nonexistent/over.yaml"), 2, "cannot read"),
    Case("config-bad", _noop, lambda s, t: [*run("--config", str(_file(t, "x.yaml", "a: [")))(s, t)],
         2, "invalid YAML"),
    Case("config-bad-value", _noop,
         lambda s, t: [*run("--config", str(_file(t, "x.yaml", "dense: {voxel_mm: .inf}")))(s, t)],
         2, "finite"),
    Case("work-is-file", _noop, lambda s, t: ["run", str(s), "--work", str(_file(t, "w", "x"))],
         7, "a file stands where a folder"),
    Case("work-inside-input", _noop, lambda s, t: ["run", str(s), "--work", str(s / "w")], 2,
         "inside the input folder"),
    Case("folder-missing", _noop, cmd("run", "{tmp}/nowhere"), 2, "does not exist"),
    Case("folder-is-file", _noop, lambda s, t: ["run", str(s / "camera.yaml")], 2,
         "is not a folder"),
    # --- other commands
    Case("measure-missing-mesh", _noop, cmd("measure", "{tmp}/none.stl"), 2, "does not exist"),
    Case("measure-not-a-mesh", _noop, lambda s, t: ["measure", str(_file(t, "m.stl", "solid x"))],
         2, "mesh"),
    Case("measure-json-is-folder", _noop,
         lambda s, t: ["measure", str(_mesh(t)), "--json", str(t)], 7, "a folder stands"),
    Case("compare-missing-ref", _noop, lambda s, t: ["compare", str(_mesh(t)), str(t / "r.stl")],
         2, "does not exist"),
    Case("targets-out-under-a-file", _noop,
         lambda s, t: ["targets", "markers", "--out", str(_file(t, "f", "x") / "sheet.pdf")], 7,
         "a file stands where a folder"),
    Case("batch-jobs-zero", _noop, lambda s, t: ["batch", str(s.parent), "--jobs", "0"], 2,
         "--jobs must be at least 1"),
    Case("batch-source-missing", _noop, cmd("batch", "{tmp}/none"), 2, "does not exist"),
    Case("synth-phantom-bogus", _noop, cmd("synth", "--phantom", "tt-cube", "--out", "{tmp}/s"), 2,
         "phantom"),
    Case("study-missing", _noop, cmd("study", "{tmp}/none.csv", "--out", "{tmp}/st"), 2,
         "does not exist|cannot read"),
]


def _file(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def _mesh(tmp: Path) -> Path:
    import trimesh

    p = tmp / "limb.stl"
    if not p.exists():
        trimesh.creation.cylinder(radius=40, height=150).export(p)
    return p


def _digest(folder: Path) -> dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


def _make_scan(root: Path) -> Path:
    scan = root / "scans" / "scan"
    scan.mkdir(parents=True)
    (scan / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)))
    (scan / "camera.yaml").write_text(CAMERA)
    (scan / "scan.yaml").write_text(SCAN)
    return scan


def test_the_corpus_is_large_and_its_names_unique() -> None:
    assert len(CASES) >= 60
    assert len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_gives_one_line_and_its_exit_code(case: Case, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    scan = _make_scan(tmp_path)
    case.change(scan)
    before = _digest(scan)
    try:
        code = main(case.args(scan, tmp_path))
    except SystemExit as exc:           # argparse's own usage errors
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("limbscan")
             or "error" in line.lower()]
    assert code == case.code, err[-2000:]
    assert "Traceback" not in err
    assert re.search(case.match, err), err[-2000:]
    assert len([ln for ln in lines if "error" in ln]) == 1, err[-2000:]
    assert max(len(ln) for ln in err.splitlines()) < 2000
    assert _digest(scan) == before                       # the input folder is untouched
    work = tmp_path / "work"
    if work.is_dir():                                    # nothing half-built is published
        assert not list(work.glob(".*.partial"))
        folder = ScanFolder(scan, work)
        assert not any(folder.done_file(s).exists() for s in STAGE_NAMES)


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EIO])
def test_os_errors_during_a_stage_are_one_line(err: int, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    # the disk fills, turns read-only, refuses or fails while the first stage reads its input
    def failing(path: Path) -> object:
        raise OSError(err, os.strerror(err), str(path))

    scan = _make_scan(tmp_path)
    monkeypatch.setattr("limbscan.stages.frames.probe_video", failing)
    code = main(["run", str(scan), "--work", str(tmp_path / "work"), "--preset", "ci"])
    out = capsys.readouterr().err
    assert code == 7, out
    assert "Traceback" not in out
    assert f"{os.strerror(err)} -- fix:" in out and str(scan / "video.mp4") in out
    assert not list((tmp_path / "work").glob(".*.partial"))
    assert not ScanFolder(scan, tmp_path / "work").done_file("frames").exists()


def _video(path: Path, frames: int = 60) -> Path:
    from limbscan.synth.encode import VideoWriter

    writer = VideoWriter(path, 160, 96, 30, preset="veryfast")
    rng = np.random.default_rng(0)
    for i in range(frames):
        img = np.full((96, 160, 3), 40 + i, np.uint8)
        img[20:70, 30 + i % 60:90 + i % 60] = rng.integers(0, 255, (50, 60, 3), dtype=np.uint8)
        writer.write(img)
    writer.close()
    return path


@pytest.mark.parametrize(("keep", "outcome"), [(0.3, "error"), (0.8, "warning"), (1.0, "clean")])
def test_a_truncated_video_is_counted_not_silently_used(tmp_path: Path, keep: float, outcome: str,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    # the moov atom comes first (+faststart), so a file cut short still opens and declares
    # all its frames: the shortfall shows in the count of decoded frames
    from limbscan.errors import InputError
    from limbscan.frames.select import score_video
    from limbscan.frames.video import probe_video

    video = _video(tmp_path / "v.mp4")
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * keep)])
    info = probe_video(video)
    assert info.n_frames == 60
    log = tmp_path / "ffmpeg.log"
    if outcome == "error":
        with pytest.raises(InputError, match=r"decodes to only \d+ of the 60 frames"):
            score_video(info, (80, 48), log, 1)
        return
    scores = score_video(info, (80, 48), log, 1)
    warned = [r for r in caplog.records if "frames it declares" in r.getMessage()]
    assert (len(warned) == 1) == (outcome == "warning")
    assert (len(scores) < 59) == (outcome == "warning")
