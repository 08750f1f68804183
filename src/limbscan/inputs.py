"""The input contract of a scan folder.

A scan folder holds one video (mp4/mov/mkv/avi) or a set of stills
(jpg/jpeg/png, at the top level or in ``photos/``), a ``camera.yaml`` with the
intrinsics, and optionally a ``scan.yaml`` (markers, limb type, ROI, config
overrides). The pipeline only ever reads it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import yaml

from limbscan.config import Checked, Ranges, from_dict
from limbscan.errors import ConfigError, InputError
from limbscan.fileio import load_yaml, read_json, write_text

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v")
STILL_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class CameraIntrinsics(Checked):
    """Pinhole intrinsics in OpenCV's convention (pixel centres at integers)."""

    model: Literal["PINHOLE", "OPENCV"] = "PINHOLE"
    """PINHOLE (no distortion) or OPENCV (k1 k2 p1 p2 [k3])."""
    width: int = 0
    height: int = 0
    fx: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def has_distortion(self) -> bool:
        return self.model == "OPENCV" and bool(np.any(self.dist != 0.0))

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera for an image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.model, width, height, self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            self.k1, self.k2, self.p1, self.p2, self.k3,
        )

    def to_yaml_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"model": self.model, "width": self.width, "height": self.height,
                               "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.model == "OPENCV":
            out.update(k1=self.k1, k2=self.k2, p1=self.p1, p2=self.p2, k3=self.k3)
        return out


@dataclass(frozen=True)
class MarkerSpec(Checked):
    """The printed ArUco markers on the base."""

    RANGES: ClassVar[Ranges] = {"size_mm": (1, 500)}

    dictionary: str = "DICT_4X4_50"
    """OpenCV predefined dictionary name."""
    size_mm: float = 20.0
    """Printed side length of one marker (black square), in millimetres."""


@dataclass(frozen=True)
class RoiSpec(Checked):
    """Clinical region of interest, measured from the distal end along the limb axis.

    At most one of the three may be given; with none, the whole limb above the
    base is the ROI."""

    length_mm: float | None = None
    """ROI length from the distal end."""
    height_mm: float | None = None
    """Height of the cut plane above the base (marker plane)."""
    landmark_mm: tuple[float, float, float] | None = None
    """A landmark point (mm, marker frame) the cut plane passes through (e.g. MPT, BAR)."""
    levels: dict[str, Any] = field(default_factory=dict)
    """Named measuring levels (e.g. ISO 8548-2's ``MPT``, ``MJL``): each a distance from
    the distal end along the axis (mm), or a point ``[x, y, z]`` (mm, marker frame) whose
    height on the axis is the level's. None given: the measure stage's default levels."""

    def named_levels(self) -> list[tuple[str, float | tuple[float, float, float]]]:
        """``levels`` as (name, distance from the distal end | point) in the given order."""
        return [(str(k), float(v) if isinstance(v, int | float) else
                 (float(v[0]), float(v[1]), float(v[2]))) for k, v in self.levels.items()]

    def check(self, source: str) -> None:
        given = [n for n in ("length_mm", "height_mm", "landmark_mm") if getattr(self, n) is not None]
        if len(given) > 1:
            raise ConfigError(f"{source}: 'roi' takes only one of {', '.join(given)}")
        for name in ("length_mm", "height_mm"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ConfigError(f"{source}: 'roi.{name}' must be positive, got {v}")
        for key, v in self.levels.items():
            _check_level(source, key, v)


LEVEL_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_.+-]{0,31}")


def _check_level(source: str, key: Any, v: Any) -> None:
    """One ``roi.levels`` entry: a short name, a distance (0-3000 mm) or a point."""
    if not isinstance(key, str) or not LEVEL_NAME.fullmatch(key):
        raise ConfigError(f"{source}: 'roi.levels' name {str(key)[:40]!r} is not a level name",
                          "use a letter then up to 31 letters, digits or _ . + - (e.g. MPT)")
    what = f"{source}: 'roi.levels.{key}'"

    def number(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

    if number(v):
        if not 0 <= v <= 3000:
            raise ConfigError(f"{what} must be a distance of 0 to 3000 mm from the distal "
                              f"end, got {v}")
        return
    if isinstance(v, list | tuple) and len(v) == 3 and all(number(x) for x in v):
        return
    raise ConfigError(f"{what} must be a distance from the distal end (mm) or a point "
                      f"[x, y, z] (mm, marker frame), got {str(v)[:40]}")


@dataclass(frozen=True)
class ScanInfo(Checked):
    """Contents of an optional ``scan.yaml``."""

    RANGES: ClassVar[Ranges] = {"repeat": (0, 10**6)}

    markers: MarkerSpec = field(default_factory=MarkerSpec)
    limb: Literal["TT", "TF", "unknown"] = "unknown"
    """Amputation level: transtibial (TT) or transfemoral (TF)."""
    roi: RoiSpec = field(default_factory=RoiSpec)
    side: Literal["left", "right", "unknown"] = "unknown"
    """Side of the residual limb (the AOP export's LEFT / RIGHT / NONE)."""
    preset: str | None = None
    """Preset used when ``--preset`` is not given."""
    config: dict[str, Any] = field(default_factory=dict)
    """Pipeline config overrides (same keys as the presets)."""
    subject: str = ""
    """Free text: subject or limb id."""
    limb_model: str = ""
    """Limb model / shape class for studies (e.g. "TT conical"); ``limbscan study`` groups by it."""
    modality: str = ""
    """Acquisition modality for studies (e.g. "phone video", "phone photo", "full-frame")."""
    repeat: int = 0
    """Repeat number of this acquisition within a study."""
    notes: str = ""
    """Free text."""


@dataclass(frozen=True)
class ScanInput:
    """What a scan folder contains, as found by :func:`inspect_folder`."""

    folder: Path
    kind: Literal["video", "stills"]
    media: tuple[Path, ...]
    camera_yaml: Path
    camera: CameraIntrinsics
    scan_yaml: Path | None
    info: ScanInfo

    @property
    def video(self) -> Path:
        return self.media[0]


def load_camera(path: Path) -> CameraIntrinsics:
    """Read and check ``camera.yaml``."""
    cam = from_dict(CameraIntrinsics, load_yaml(path), str(path))
    if cam.width <= 0 or cam.height <= 0:
        raise ConfigError(f"{path}: 'width' and 'height' must be positive image sizes")
    if max(cam.width, cam.height) > MAX_IMAGE_SIDE:
        raise ConfigError(f"{path}: an image of {cam.width}x{cam.height} pixels is not a camera's",
                          f"give the image size in pixels (at most {MAX_IMAGE_SIDE} a side)")
    if cam.fx <= 0 or cam.fy <= 0:
        raise ConfigError(f"{path}: 'fx' and 'fy' must be positive focal lengths in pixels")
    if max(cam.fx, cam.fy) > 100 * max(cam.width, cam.height):
        raise ConfigError(f"{path}: focal length {max(cam.fx, cam.fy):g} px is over 100 times "
                          f"the image size", "give fx, fy in pixels (e.g. from limbscan calibrate)")
    if np.any(np.abs(cam.dist) > 100):
        raise ConfigError(f"{path}: distortion coefficients {cam.dist.tolist()} are not a lens's",
                          "recalibrate with limbscan calibrate")
    if not (0 < cam.cx < cam.width and 0 < cam.cy < cam.height):
        raise ConfigError(f"{path}: principal point ({cam.cx}, {cam.cy}) lies outside the "
                          f"{cam.width}x{cam.height} image")
    if cam.model == "PINHOLE" and np.any(cam.dist != 0.0):
        raise ConfigError(f"{path}: distortion coefficients need 'model: OPENCV'")
    return cam


def load_scan_info(path: Path | None) -> ScanInfo:
    if path is None:
        return ScanInfo()
    info = from_dict(ScanInfo, load_yaml(path), str(path))
    info.roi.check(str(path))
    if info.markers.size_mm <= 0:
        raise ConfigError(f"{path}: 'markers.size_mm' must be positive")
    check_dictionary(info.markers.dictionary, str(path))
    return info


def dictionary_names() -> list[str]:
    """Names of OpenCV's predefined ArUco/AprilTag dictionaries."""
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and
                  isinstance(getattr(cv2.aruco, n), int))


def check_dictionary(name: str, source: str = "") -> int:
    """The OpenCV code of the predefined ArUco dictionary ``name`` (``markers.dictionary``);
    any other name is a ConfigError naming ``source``."""
    import cv2

    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        where = f"{source}: 'markers.dictionary' " if source else ""
        raise ConfigError(f"{where}{name[:60]!r} is not an ArUco dictionary",
                          f"use one of OpenCV's names, e.g. {', '.join(dictionary_names()[:4])}")
    return code


MAX_IMAGE_SIDE = 16384
MAX_IMAGE_PIXELS = 200_000_000
"""Stills larger than this are refused from their header, before anything decodes them."""


def check_still(path: Path) -> tuple[int, int]:
    """A still's size from its header (nothing is decoded); unreadable or absurd: an error."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            w, h = img.size
    except Image.DecompressionBombError as exc:
        raise InputError(f"photo {path} claims more than {MAX_IMAGE_PIXELS // 1_000_000} MP",
                         f"give photos of at most {MAX_IMAGE_SIDE} px a side") from exc
    except (OSError, ValueError) as exc:
        raise InputError(f"photo {path} cannot be read as an image "
                         f"({type(exc).__name__}: {str(exc)[:80]})",
                         "remove the file or replace it with the camera's original") from exc
    if w <= 0 or h <= 0 or max(w, h) > MAX_IMAGE_SIDE or w * h > MAX_IMAGE_PIXELS:
        raise InputError(f"photo {path} claims {w}x{h} pixels",
                         f"give photos of at most {MAX_IMAGE_SIDE} px a side "
                         f"({MAX_IMAGE_PIXELS // 1_000_000} MP)")
    return w, h


def _inside(folder: Path, path: Path) -> None:
    """Files of a scan folder must lie in it (a link to elsewhere is refused)."""
    target = path.resolve()
    root = folder.resolve()
    if target != root and root not in target.parents:
        raise InputError(f"{path} links to {target}, outside the scan folder",
                         "copy the file into the scan folder instead of linking to it")


class InputFolder:
    """A scan folder, the pipeline's read-only input: the one object that knows its file names.

    ``camera.yaml`` (intrinsics), optional ``scan.yaml`` (markers, limb, ROI, config), the
    media (one video, or stills at the top level or in ``photos/``) and, for synthetic
    scans, ``ground_truth/`` (``limb.ply``, ``cameras.json``, ``markers.json``,
    ``synth.json``, ``masks/<kind>/``). Only writers of scan folders (``limbscan synth``,
    ``limbscan calibrate``) call the ``save_`` methods."""

    CAMERA = "camera.yaml"
    SCAN = "scan.yaml"
    PHOTOS = "photos"
    GROUND_TRUTH = "ground_truth"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    # ------------------------------------------------------------------ inputs
    @property
    def camera_yaml(self) -> Path:
        return self.folder / self.CAMERA

    @property
    def scan_yaml(self) -> Path:
        return self.folder / self.SCAN

    @property
    def photos_dir(self) -> Path:
        return self.folder / self.PHOTOS

    def load_camera(self) -> CameraIntrinsics:
        return load_camera(self.camera_yaml)

    def save_camera(self, camera: CameraIntrinsics) -> None:
        write_text(self.camera_yaml, yaml.safe_dump(camera.to_yaml_dict(), sort_keys=False))

    def load_scan_info(self) -> ScanInfo:
        """``scan.yaml``, or the defaults when the folder has none."""
        return load_scan_info(self.scan_yaml if self.scan_yaml.is_file() else None)

    def load_scan_yaml(self) -> dict[str, Any]:
        """``scan.yaml`` as a plain mapping (empty when there is none)."""
        return load_yaml(self.scan_yaml) if self.scan_yaml.is_file() else {}

    def save_scan_yaml(self, text: str) -> None:
        write_text(self.scan_yaml, text)

    def check_exists(self) -> None:
        if not self.folder.exists():
            raise InputError(f"scan folder {self.folder} does not exist",
                             "give the folder that holds the video or photos and camera.yaml")
        if not self.folder.is_dir():
            raise InputError(f"{self.folder} is not a folder",
                             "give the folder that holds the video or photos, not a file")

    def media_files(self) -> tuple[list[Path], list[Path]]:
        """(videos, stills) found at the top level and in ``photos/``, sorted."""
        videos: list[Path] = []
        stills: list[Path] = []
        candidates = list(self.folder.iterdir())
        if self.photos_dir.is_dir():
            candidates += list(self.photos_dir.iterdir())
        for p in sorted(candidates):
            if not p.is_file() or p.name.startswith("."):
                continue
            suffix = p.suffix.lower()
            if suffix in VIDEO_SUFFIXES:
                videos.append(p)
            elif suffix in STILL_SUFFIXES:
                stills.append(p)
        return videos, stills

    def inspect(self, allow_mixed: bool = False) -> ScanInput:
        """Check the folder against the input contract and describe it."""
        return inspect_folder(self.folder, allow_mixed)

    # ------------------------------------------------------------------ ground truth
    @property
    def ground_truth_dir(self) -> Path:
        return self.folder / self.GROUND_TRUTH

    @property
    def truth_mesh(self) -> Path:
        """The true limb surface (PLY, mm, marker frame)."""
        return self.ground_truth_dir / "limb.ply"

    @property
    def truth_cameras(self) -> Path:
        return self.ground_truth_dir / "cameras.json"

    @property
    def truth_markers(self) -> Path:
        return self.ground_truth_dir / "markers.json"

    @property
    def truth_phantom(self) -> Path:
        """Facts of the rendered phantom (analytic volume, ROI height, ...)."""
        return self.ground_truth_dir / "phantom.json"

    @property
    def truth_synth(self) -> Path:
        """The renderer's configuration of a synthetic scan."""
        return self.ground_truth_dir / "synth.json"

    def truth_masks_dir(self, kind: str = "object") -> Path:
        return self.ground_truth_dir / "masks" / kind

    def has_ground_truth(self) -> bool:
        return self.truth_mesh.is_file()

    def load_truth_cameras(self) -> dict[str, Any]:
        data: dict[str, Any] = read_json(self.truth_cameras)
        return data

    def load_truth_markers(self) -> dict[str, Any]:
        data: dict[str, Any] = read_json(self.truth_markers)
        return data

    def load_truth_synth(self) -> dict[str, Any]:
        data: dict[str, Any] = read_json(self.truth_synth)
        return data


def inspect_folder(folder: Path, allow_mixed: bool = False) -> ScanInput:
    """Check a scan folder against the input contract and describe it."""
    folder = Path(folder)
    inp = InputFolder(folder)
    inp.check_exists()
    videos, stills = inp.media_files()
    if not videos and not stills:
        raise InputError(
            f"{folder} holds no video ({'/'.join(s[1:] for s in VIDEO_SUFFIXES)}) and no photos "
            f"({'/'.join(s[1:] for s in STILL_SUFFIXES)})",
            "put one video or a set of photos of the limb in the folder")
    if videos and stills and not allow_mixed:
        raise InputError(
            f"{folder} holds both a video ({videos[0].name}) and photos ({stills[0].name}, ...)",
            "keep either one video or a set of photos per scan folder "
            "(or set frames.allow_mixed: true)")
    if len(videos) > 1 and not allow_mixed:
        raise InputError(f"{folder} holds {len(videos)} videos "
                         f"({', '.join(v.name for v in videos[:3])})",
                         "keep one video per scan folder (or set frames.allow_mixed: true)")
    for p in (*videos, *stills, inp.camera_yaml, inp.scan_yaml):
        if p.exists() or p.is_symlink():
            _inside(folder, p)
    camera_yaml = inp.camera_yaml
    if not camera_yaml.is_file():
        raise InputError(f"{camera_yaml} is missing",
                         "write the intrinsics (model, width, height, fx, fy, cx, cy) to "
                         "camera.yaml, e.g. with 'limbscan calibrate'")
    camera = load_camera(camera_yaml)
    scan_yaml = inp.scan_yaml
    info = load_scan_info(scan_yaml if scan_yaml.is_file() else None)
    kind: Literal["video", "stills"] = "video" if videos else "stills"
    media = tuple(videos + stills) if allow_mixed else tuple(videos or stills)
    for still in (p for p in media if p.suffix.lower() in STILL_SUFFIXES):
        check_still(still)
    return ScanInput(folder=folder, kind=kind, media=media, camera_yaml=camera_yaml,
                     camera=camera, scan_yaml=scan_yaml if scan_yaml.is_file() else None,
                     info=info)
