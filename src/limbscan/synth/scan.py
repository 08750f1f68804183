"""Render a complete synthetic scan folder with its ground truth.

Output (all lengths in mm, marker frame)::

    OUT/video.mp4 | OUT/photos/photo_XXXX.jpg
    OUT/camera.yaml             intrinsics exactly as rendered (OpenCV convention)
    OUT/scan.yaml               markers, limb type, ROI, pipeline preset
    OUT/ground_truth/limb.ply   watertight limb surface closed by the base disc
    OUT/ground_truth/cameras.json, markers.json, phantom.json, synth.json
    OUT/ground_truth/masks/{object,limb}/frame_XXXXXX.png
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import logging
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
import yaml

from limbscan.errors import InputError
from limbscan.fileio import replace_dir, write_bytes, write_image, write_json
from limbscan.inputs import InputFolder
from limbscan.logs import progress
from limbscan.scanfolder import frame_name
from limbscan.synth import cameras as cm
from limbscan.synth import imperfections as imp
from limbscan.synth import markers_base as mb
from limbscan.synth.encode import VideoWriter, write_jpeg
from limbscan.synth.phantoms import Phantom, get_phantom
from limbscan.synth.render import ID_BASE, ID_LIMB, Renderer, build_scene

log = logging.getLogger(__name__)

SYNTH_PRESETS = ("ci", "video", "photo", "4k")
_NEW_AT_DEFAULT = ("azimuth_gap_deg",)
"""SynthConfig options that ``ground_truth/synth.json`` lists only when they differ from
their default (scans rendered before they existed stay byte-identical)."""


@dataclass(frozen=True)
class SynthConfig:
    """How a synthetic scan is rendered (a preset, optionally with overrides)."""

    kind: Literal["video", "stills"] = "video"
    """Video along a continuous path, or shuttered stills."""
    width: int = 960
    height: int = 540
    fps: int = 30
    """Video frame rate."""
    duration_s: float = 7.0
    """Length of the video path (three rings)."""
    shots: int = 60
    """Number of stills (stills only)."""
    focal_equiv_mm: float = 27.9
    """35 mm-equivalent focal length (Pixel 6a main camera)."""
    distance_mm: float = 500.0
    """Camera distance to the aim point (TF phantoms get 20 % more)."""
    samples: int = 4
    """MSAA samples."""
    texels_per_mm: float = 16.0
    """Upper bound of the limb texture resolution; the renderer uses about twice the image's
    pixels per mm at the camera distance, up to this."""
    distortion: tuple[float, float] | None = None
    """Radial distortion (k1, k2); camera.yaml becomes model OPENCV."""
    blur_fraction: float = 0.15
    """Fraction of frames with handheld motion blur (0: none)."""
    blur_px: tuple[float, float] = (0.006, 0.016)
    """Blur length range as a fraction of the image width."""
    noise_sigma: float = 1.5
    """Sensor read noise (8-bit units, 0: none)."""
    shot_noise: float = 0.04
    """Shot noise variance per 8-bit intensity unit (0: none)."""
    exposure_variation: float = 0.08
    """Relative amplitude of the slow auto-exposure drift (0: none)."""
    crf: int = 18
    """x264 constant rate factor (video)."""
    x264_preset: str = "veryfast"
    """x264 speed preset (phones encode in hardware at a similar quality per bit)."""
    jpeg_quality: int = 92
    """JPEG quality (stills)."""
    mask_every: int = 1
    """Ground-truth masks for every n-th frame."""
    encoder_threads: int = 1
    """x264 threads (one keeps reruns byte-identical)."""
    pipeline_preset: str = "ci"
    """Pipeline preset written to scan.yaml."""
    skin_tone: int | None = None
    """Index into texture.SKIN_TONES (None: chosen by the seed)."""
    marker_dictionary: str = "DICT_4X4_50"
    """ArUco dictionary of the printed markers (written to scan.yaml)."""
    marker_size_mm: float = 20.0
    """Printed marker side (mm, written to scan.yaml)."""
    lens_blur_px: float = 0.0
    """Gaussian lens blur (sigma, px) of every frame in linear light: defocus (0: none)."""
    sharpen: float = 0.0
    """Unsharp-mask amount on the encoded frames (radius 1.5 px), as phones process their
    images (0: none)."""
    shading: float = 0.0
    """Uneven light: each frame's linear light falls off by up to this fraction along a
    random direction across the image (0: none)."""
    azimuth_gap_deg: float = 0.0
    """A sector of this width (degrees) that the camera path leaves out, the same on every
    ring: a capture that skips one side (0: none; :func:`limbscan.synth.cameras.ring_path`)."""

    @property
    def n_frames(self) -> int:
        return self.shots if self.kind == "stills" else round(self.duration_s * self.fps)


PRESETS: dict[str, SynthConfig] = {
    "ci": SynthConfig(),
    "video": SynthConfig(width=1920, height=1080, duration_s=120.0, mask_every=10,
                         pipeline_preset="video"),
    "4k": SynthConfig(width=3840, height=2160, duration_s=120.0, mask_every=20, crf=20,
                      pipeline_preset="video"),
    "photo": SynthConfig(kind="stills", width=4000, height=3000, shots=60,
                         blur_fraction=0.05, focal_equiv_mm=26.0, pipeline_preset="photo"),
}


def preset_config(preset: str, **overrides: Any) -> SynthConfig:
    if preset not in PRESETS:
        raise InputError(f"unknown synth preset '{preset}'", f"use one of {', '.join(SYNTH_PRESETS)}")
    fields = {f.name for f in dataclasses.fields(SynthConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise InputError(f"unknown synth option(s) {', '.join(bad)}")
    cfg = dataclasses.replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
    if cfg.width < 16 or cfg.height < 16:
        raise InputError(f"image size {cfg.width}x{cfg.height} is too small", "use at least 16x16")
    if cfg.n_frames < 1:
        raise InputError("the scan would have no frames", "use a positive duration or shot count")
    if not 0.0 <= cfg.blur_fraction <= 1.0:
        raise InputError(f"blur fraction {cfg.blur_fraction} is not in [0, 1]")
    if not 0.0 <= cfg.shading <= 0.9:
        raise InputError(f"shading {cfg.shading} is not in [0, 0.9]")
    if cfg.lens_blur_px < 0 or cfg.sharpen < 0:
        raise InputError("lens blur and sharpening must not be negative")
    if cfg.marker_size_mm <= 0:
        raise InputError(f"marker size {cfg.marker_size_mm} mm must be positive")
    if not 0.0 <= cfg.azimuth_gap_deg <= 270.0:
        raise InputError(f"azimuth gap {cfg.azimuth_gap_deg} deg is not in [0, 270]")
    return cfg


@dataclass
class FrameRecord:
    index: int
    time_s: float
    pose: cm.Pose
    blur_px: float = 0.0
    blur_angle_deg: float = 0.0
    gain: float = 1.0

    def to_json(self, K: np.ndarray) -> dict[str, Any]:
        return {"index": self.index, "time_s": self.time_s, "K": K.tolist(),
                "R": self.pose.R.tolist(), "t": self.pose.t.tolist(), "ring": self.pose.ring,
                "blurred": self.blur_px > 0, "blur_px": round(self.blur_px, 3),
                "blur_angle_deg": round(self.blur_angle_deg, 2), "exposure_gain": round(self.gain, 5)}


@dataclass
class SynthResult:
    out: Path
    n_frames: int
    seconds: float
    seconds_per_frame: float
    summary: dict[str, Any] = field(default_factory=dict)


def plan_frames(cfg: SynthConfig, phantom: Phantom, seed: int) -> tuple[list[FrameRecord], float]:
    """Poses, blur and exposure of every frame (independent of rendering)."""
    distance = cfg.distance_mm * (1.2 if phantom.limb == "TF" else 1.0)
    aim = 0.42 * phantom.height_mm
    rng = np.random.default_rng([seed, 10])
    if cfg.kind == "video":
        poses = cm.ring_path(rng, cfg.n_frames, cfg.fps, distance, aim,
                             azimuth_gap_deg=cfg.azimuth_gap_deg)
        times = [i / cfg.fps for i in range(cfg.n_frames)]
    else:
        poses = cm.still_poses(rng, cfg.n_frames, distance, aim,
                               azimuth_gap_deg=cfg.azimuth_gap_deg)
        times = [4.0 * i for i in range(cfg.n_frames)]
    exposure = cm.Jitter(np.random.default_rng([seed, 11]), 1, n_terms=4, f_lo=0.05, f_hi=0.4)
    records = []
    for i, (pose, ts) in enumerate(zip(poses, times, strict=True)):
        r = np.random.default_rng([seed, 12, i])
        rec = FrameRecord(index=i, time_s=ts, pose=pose)
        if cfg.blur_fraction > 0 and r.random() < cfg.blur_fraction:
            lo, hi = cfg.blur_px
            rec.blur_px = float(r.uniform(lo, hi) * cfg.width)
            rec.blur_angle_deg = float(r.uniform(0, 180))
        if cfg.exposure_variation > 0:
            g = cfg.exposure_variation * float(exposure(ts if cfg.kind == "video" else float(i))[0])
            rec.gain = float(np.exp(g + (r.normal(0, 0.3 * cfg.exposure_variation)
                                         if cfg.kind == "stills" else 0.0)))
        records.append(rec)
    return records, distance


def scan_yaml(phantom: Phantom, cfg: SynthConfig, layout: mb.MarkerLayout, seed: int, name: str) -> str:
    data = {
        "markers": {"dictionary": layout.dictionary, "size_mm": float(layout.size_mm)},
        "limb": phantom.limb,
        "roi": {"height_mm": roi_height_mm(phantom)},
        "preset": cfg.pipeline_preset,
        "subject": f"synthetic {name} seed {seed}",
        "notes": "rendered by limbscan synth; exact ground truth in ground_truth/",
    }
    return yaml.safe_dump(data, sort_keys=False)


def mesh_volume_above(mesh: trimesh.Trimesh, z_cut: float) -> float:
    """Volume of a closed mesh above the plane z = ``z_cut`` (capped slice)."""
    part = trimesh.intersections.slice_mesh_plane(mesh, [0.0, 0.0, 1.0], [0.0, 0.0, z_cut], cap=True)
    return float(part.volume)


def roi_height_mm(phantom: Phantom) -> float:
    """Cut plane of the clinical ROI above the base (the ROI runs to the distal end)."""
    return 25.0 if phantom.limb == "TT" else 35.0


def synthesize(phantom_name: str, out: Path, preset: str = "ci", seed: int = 0,
               overwrite: bool = False, **overrides: Any) -> SynthResult:
    """Render a synthetic scan into ``out`` (built in a temporary sibling, then renamed)."""
    t0 = time.perf_counter()
    cfg = preset_config(preset, **overrides)
    out = Path(out)
    phantom = get_phantom(phantom_name)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} is a file", "give a folder path for --out")
    with _lock(out):
        if out.exists() and any(out.iterdir()) and not overwrite:
            raise InputError(f"output folder {out} exists and is not empty",
                             "give a new folder, or pass --overwrite")
        return _render(phantom, phantom_name, preset, cfg, out, seed, t0)


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """Serialise renders into the same folder (e.g. a shared cache) across processes."""
    lock_path = out.with_name(f".{out.name}.lock")
    with open(lock_path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _render(phantom: Phantom, phantom_name: str, preset: str, cfg: SynthConfig, out: Path, seed: int,
            t0: float) -> SynthResult:
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        result = _render_into(tmp, phantom, phantom_name, cfg, seed, t0, preset)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for path in [tmp, *tmp.rglob("*")]:  # readable by everyone (shared caches)
        path.chmod(0o755 if path.is_dir() else 0o644)
    replace_dir(tmp, out)
    log.info("synthetic scan %s: %d frames in %.1f s (%.3f s/frame) -> %s", phantom_name, result.n_frames,
             result.seconds, result.seconds_per_frame, out)
    return SynthResult(out=out, n_frames=result.n_frames, seconds=result.seconds,
                       seconds_per_frame=result.seconds_per_frame, summary=result.summary)


def _render_into(tmp: Path, phantom: Phantom, phantom_name: str, cfg: SynthConfig, seed: int, t0: float,
                 preset: str) -> SynthResult:
    layout = mb.layout(cfg.marker_dictionary, cfg.marker_size_mm)
    camera = cm.intrinsics(cfg.width, cfg.height, cfg.focal_equiv_mm, cfg.distortion)
    records, distance = plan_frames(cfg, phantom, seed)
    texels = min(cfg.texels_per_mm, max(2.0, 2.0 * camera.fx / (distance - phantom.base_radius_mm)))
    scene = build_scene(phantom, layout, seed, texels, cfg.skin_tone)
    dmap = imp.DistortionMap(camera) if camera.has_distortion else None
    rw, rh = (dmap.canvas_width, dmap.canvas_height) if dmap else (cfg.width, cfg.height)
    render_K = dmap.canvas_K if dmap else camera.K
    folder = InputFolder(tmp)
    gt_object, gt_limb = folder.truth_masks_dir("object"), folder.truth_masks_dir("limb")
    gt_object.mkdir(parents=True)
    gt_limb.mkdir(parents=True)
    renderer = Renderer(scene, rw, rh, cfg.samples)
    t_render = time.perf_counter()
    writer = VideoWriter(tmp / "video.mp4", cfg.width, cfg.height, cfg.fps, cfg.crf, cfg.x264_preset,
                         cfg.encoder_threads) if cfg.kind == "video" else None
    try:
        for rec in progress(records, "rendering frames"):
            pose = rec.pose
            img = renderer.render_linear(render_K, pose.R, pose.t)
            if dmap:
                img = dmap.apply(img)
            if rec.index % cfg.mask_every == 0:
                ids = renderer.render_ids(render_K, pose.R, pose.t)
                if dmap:
                    ids = dmap.apply(ids, nearest=True)
                name = frame_name(rec.index)
                write_image(gt_object / name, np.where(ids >= ID_BASE, 255, 0).astype(np.uint8))
                write_image(gt_limb / name, np.where(ids == ID_LIMB, 255, 0).astype(np.uint8))
            if cfg.lens_blur_px > 0:
                img = imp.apply_lens_blur(img, cfg.lens_blur_px)
            if rec.blur_px > 0:
                img = imp.apply_motion_blur(img, rec.blur_px, np.radians(rec.blur_angle_deg))
            if cfg.shading > 0:
                img = imp.apply_shading(img, cfg.shading, np.random.default_rng([seed, 17, rec.index]))
            noise_rng = np.random.default_rng([seed, 13, rec.index])
            img = imp.apply_exposure_and_noise(img, rec.gain, noise_rng, cfg.noise_sigma, cfg.shot_noise)
            if cfg.sharpen > 0:
                img = imp.apply_sharpening(img, cfg.sharpen)
            if writer is not None:
                writer.write(img)
            else:
                write_jpeg(folder.photos_dir / f"photo_{rec.index:04d}.jpg", img, cfg.jpeg_quality)
        if writer is not None:
            writer.close()
            writer = None
    finally:
        if writer is not None:
            writer.abort()
        renderer.release()
    render_s = time.perf_counter() - t_render
    # scan folder files
    folder.save_camera(camera)
    folder.save_scan_yaml(scan_yaml(phantom, cfg, layout, seed, phantom_name))
    ply = phantom.mesh.export(file_type="ply", encoding="binary")
    write_bytes(folder.truth_mesh, ply if isinstance(ply, bytes) else str(ply).encode())
    write_json(folder.truth_cameras, {"width": cfg.width, "height": cfg.height,
                                     "frames": [r.to_json(camera.K) for r in records]})
    write_json(folder.truth_markers, layout.to_json())
    info = phantom.info()
    roi_z = roi_height_mm(phantom)
    info["roi"] = {"height_mm": roi_z, "analytic_volume_mm3": phantom.volume_above(roi_z),
                   "mesh_volume_mm3": mesh_volume_above(phantom.mesh, roi_z)}
    write_json(folder.truth_phantom, info)
    total = time.perf_counter() - t0
    config = dataclasses.asdict(cfg)
    for key in _NEW_AT_DEFAULT:  # options added later are recorded only when set, so the
        if config[key] == getattr(SynthConfig, key):  # default scans stay byte-identical
            del config[key]
    summary = {"phantom": phantom_name, "preset": preset, "seed": seed,
               "config": config, "frames": len(records),
               "blurred_frames": sum(r.blur_px > 0 for r in records),
               "camera_distance_mm": distance, "render_size": [rw, rh]}
    write_json(folder.truth_synth, summary)
    summary = {**summary, "seconds_total": round(total, 2),
               "seconds_per_frame": round(render_s / max(len(records), 1), 4)}
    return SynthResult(out=tmp, n_frames=len(records), seconds=total,
                       seconds_per_frame=render_s / max(len(records), 1), summary=summary)
