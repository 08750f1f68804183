"""Typed configuration: one frozen dataclass per stage inside one pipeline config.

Defaults live here, in code. Presets (``limbscan/presets/*.yaml``, shipped inside
the package) are overlays; a scan's ``scan.yaml`` ``config:``
section and ``--config FILE`` are laid over them in that order. Every overlay is
checked strictly: an unknown key or a value of the wrong type is a
:class:`~limbscan.errors.ConfigError` naming the key and the file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import reprlib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, get_args, get_origin

from limbscan.errors import ConfigError
from limbscan.fileio import load_yaml

T = TypeVar("T")

PRESETS = ("video", "photo", "fullframe", "fast", "ci")


Ranges = dict[str, tuple[float, float]]


class RangeError(ConfigError):
    """A value outside its range; :func:`overlay` adds the key's full name and the file."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"'{key}' {reason}")
        self.key = key
        self.reason = reason


class Checked:
    """Checks a frozen dataclass's values when it is built (also by ``dataclasses.replace``):
    every float finite, every value named in ``RANGES`` within its closed interval (None,
    where a field allows it, is not checked)."""

    RANGES: ClassVar[Ranges] = {}

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise RangeError(f.name, f"must be a finite number, got {value}")
            bounds = self.RANGES.get(f.name)
            if bounds is None or value is None:
                continue
            lo, hi = bounds
            for v in (value if isinstance(value, tuple) else (value,)):
                if not lo <= v <= hi:
                    raise RangeError(f.name, f"must be between {lo:g} and {hi:g}, got {v!r}")


@dataclass(frozen=True)
class FramesConfig(Checked):
    """Stage A: frame extraction and sharpness-based selection."""

    RANGES: ClassVar[Ranges] = {
        "target_frames": (1, 100000), "min_frames": (1, 100000), "window_s": (0.01, 600),
        "window_quantile": (0, 1), "window_min_ratio": (0, 1), "min_spacing": (0, 1),
        "score_width": (16, 8192), "max_side": (0, 16384), "still_blur_ratio": (0, 1),
        "marker_frames": (0, 100000)}

    target_frames: int = 150
    """Number of frames to keep from a video (well spread over time)."""
    min_frames: int = 20
    """Fewer sharp frames than this is an error."""
    window_s: float = 1.0
    """Length of the moving window (seconds) for the local sharpness threshold."""
    window_quantile: float = 0.5
    """A frame must be at least this quantile of sharpness within its window."""
    window_min_ratio: float = 0.6
    """A frame must also reach this fraction of the sharpest frame within its window."""
    min_spacing: float = 0.34
    """Kept video frames are at least this fraction of the slot length apart (slot =
    video length / target_frames)."""
    score_width: int = 480
    """Width (px) of the grey image the Laplacian variance is computed on."""
    max_side: int = 0
    """Downscale selected frames so the longer side is at most this (0: keep)."""
    still_blur_ratio: float = 0.35
    """Stills sharper than this fraction of the median sharpness are kept."""
    allow_mixed: bool = False
    """Accept several videos, or videos mixed with stills, in one scan folder."""
    marker_frames: int = 0
    """Video only: also write up to this many further locally sharp frames, grey, to
    ``01_frames/marker_frames/`` for stage C alone (0: none). The marker map's error is
    corner noise averaged over its views, so more views of the base sharpen it; no
    other stage reads these frames (``ci``: all of them, about 90 at 960x540)."""


@dataclass(frozen=True)
class MasksConfig(Checked):
    """Stage B: foreground masks (limb and marker base)."""

    RANGES: ClassVar[Ranges] = {
        "input_size": (32, 2048), "threshold": (0, 1), "max_height_mm": (1, 5000),
        "footprint_margin": (0, 10), "grabcut_size": (32, 8192), "grabcut_iterations": (1, 100),
        "base_thickness_mm": (0, 200), "hull_votes": (0, 1000), "hull_min_fraction": (0, 1),
        "hull_voxel_mm": (0.5, 100), "min_markers_for_bounds": (0, 1000), "outlier_ratio": (0, 100)}

    backend: Literal["onnx", "grabcut"] = "onnx"
    """Segmentation backend: an ONNX salient-object model, or GrabCut with no weights."""
    model: str = "u2netp"
    """Model name in the models folder (u2netp, u2net) or a path to an .onnx file."""
    input_size: int = 320
    """Square input size of the ONNX model."""
    threshold: float = 0.5
    """Threshold on the min-max normalised model output."""
    refine: Literal["none", "grabcut"] = "grabcut"
    """Refine the model's mask with GrabCut seeded from it."""
    use_markers: bool = True
    """Use the ArUco markers to crop and to keep only the object on the base."""
    prior: Literal["map", "frame"] = "map"
    """Where a frame's marker prior comes from. ``map``: every marker of stage C's map,
    projected with the frame's pose from stage C (also the markers hidden or out of view,
    so a frame low down that shows two markers is bounded as well as one that shows the
    ring); frames stage C did not pose fall back to ``frame``. ``frame``: the markers
    detected in the frame."""
    max_height_mm: float = 600.0
    """Tallest object above the marker plane: the crop is the projected prism over the
    marker outline up to this height."""
    footprint_margin: float = 1.0
    """The marker outline is widened by this fraction of its radius for the crop."""
    grabcut_size: int = 480
    """GrabCut runs on the crop scaled so its longer side is at most this (px)."""
    grabcut_iterations: int = 5
    """GrabCut iterations."""
    base_thickness_mm: float = 12.0
    """Thickness of the marker base under the marker plane: the mask is swept down the base
    normal by this much, so that the base's side faces are object (0: markers on a sheet)."""
    hull_votes: int = 2
    """Masks of the frames stage C posed are cut to their common visual hull: a voxel
    goes when this many views see it outside their masks (a patch of ground that one view
    took for the base; 2: one wrong mask carves nothing; 0: off)."""
    hull_min_fraction: float = 0.25
    """... and at least this fraction of the views that see it do (a part of the limb
    that the backend misses in many views, as GrabCut can, is not carved from the rest)."""
    hull_voxel_mm: float = 5.0
    """Voxel size of that hull (mm); each mask keeps its own outline within half a voxel."""
    min_markers_for_bounds: int = 6
    """Frames showing fewer markers keep the plain marker prism (no tighter bounds, no
    removal of floating parts): a plane and ring fitted to a few markers seen from low
    down can be far off."""
    drop_floating: bool = True
    """Remove mask parts whose lower edge, with background under it, meets the ground
    outside the prism's foot (background objects joined to the limb in the image)."""
    outlier_ratio: float = 0.5
    """A mask whose foreground fraction differs from its neighbours' median by more than
    this fraction is flagged in the report."""


@dataclass(frozen=True)
class MarkersConfig(Checked):
    """Stage C: ArUco marker map and camera poses."""

    RANGES: ClassVar[Ranges] = {
        "min_frames": (1, 100000), "min_tags_per_frame": (1, 1000), "loss_scale_px": (0.01, 100),
        "max_frame_rms_px": (0.01, 1000), "max_observation_rms_px": (0.01, 1000),
        "min_marker_px": (1, 10000), "min_tag_frames": (1, 100000),
        "warn_side_spread_percent": (0, 100), "warn_frame_rms_px": (0, 1000),
        "unmeasured_dilation_sigma_factor": (1, 1e6), "outlier_noise_factor": (1, 1000),
        "max_planarity_rms_mm": (0, 1000)}

    min_frames: int = 5
    """Markers must be seen in at least this many frames."""
    min_tags_per_frame: int = 1
    """Frames seeing fewer tags are not used for the map."""
    loss: Literal["linear", "huber", "soft_l1", "cauchy"] = "huber"
    """Robust loss of the joint bundle adjustment."""
    loss_scale_px: float = 1.0
    """Scale of the robust loss, in pixels."""
    max_frame_rms_px: float = 3.0
    """Frames whose corner reprojection RMS exceeds this after optimisation are dropped."""
    max_observation_rms_px: float = 2.0
    """The floor (px) of the misdetection limit: no observation fitting the map better
    than this is dropped."""
    outlier_noise_factor: float = 5.0
    """A marker observation whose reprojection RMS exceeds this many times the RMS expected
    of it (the map's median observation RMS, scaled by its corners' standard error: small
    or blurred markers are noisier) is a misdetection: it is dropped, logged and listed in
    ``report.json`` with its reason (and taken back if it fits the final map). The same
    factor of the median scales ``max_frame_rms_px``."""
    max_planarity_rms_mm: float = 0.1
    """The printed markers lie on one flat base: a map whose tag corners lie further than
    this (RMS, mm) from their plane is bent (intrinsics or distortion that do not fit the
    camera, or a solve that settled in a wrong minimum) and its scale cannot be trusted
    (1.1 mm RMS came with 1.3 % of scale on real photographs). It is solved again from
    other start images; if it stays bent the stage stops with an error. 0: no check
    (markers that are not on one flat surface)."""
    marker_ids: tuple[int, ...] = ()
    """Ids printed on the base (empty: any id of the dictionary); other ids are rejected."""
    min_marker_px: float = 8.0
    """Detections with a side shorter than this (px) are rejected."""
    min_tag_frames: int = 2
    """Tags seen in fewer frames than this are left out of the map."""
    weight_by_precision: bool = True
    """Weight each marker observation by the precision of its fitted edges."""
    correct_dilation: bool = True
    """Remove the apparent growth or shrinkage of the black outlines, measured per image
    against the inner edges of the marker border (opposite polarity, so they move the
    other way). A camera blurs in linear light and then applies its tone curve, which
    moves the 50 % level of every edge into the black: uncorrected, the markers look
    about 0.3 px smaller and the whole map comes out about 2 % too large (`limbscan
    synth` renders this way); toner spread on the print does the opposite."""
    dilation_edge: Literal["level", "centroid"] = "level"
    """How the border's inner edges are located for ``correct_dilation``: 'level' as the
    outer edges are (where the profile crosses the mean of its ends; both polarities
    measured alike); 'centroid' by the centroid of the gradient (it cancels the synthetic
    renderer's mipmap blur on 20-28 px markers, but is 0.05-0.1 % worse in scale on the
    real-like conditions)."""
    dilation_per_tag: bool = False
    """With ``correct_dilation``, remove each tag's own measured dilation (blur and defocus
    vary across an image) instead of the image's median; tags whose inner edges cannot be
    measured (borders under 4 px) get the median. On the real-like conditions it is better
    on sharp markers and worse under defocus (a 1.5 px blur: -0.23 % instead of -0.01 %)."""
    common_level: bool = True
    """Locate each marker side's outer edge at one grey level, the median of its profiles'
    mid-levels, instead of each profile at the mean of its own two-sample ends (and, with
    ``dilation_edge: level``, the inner edges of that side's border at the same level). On
    real photographs of a ChArUco board it kept the scale within -0.011 ... +0.060 % on three
    cameras (per-profile levels: up to +1.27 %); on the real-like renders of
    ``scripts/bench_markers_conditions.py`` it took a 1.5 px defocus from -0.41 to -0.01 %
    and the RMS scale error over the conditions from 0.15 to 0.08 %."""
    warn_side_spread_percent: float = 0.2
    """Warn (log and ``report.json`` ``warnings``) when the tags' freely re-triangulated
    sides spread by more than this (%): corners that disagree this much (blurred, small or
    bent markers) leave the scale uncertain by about as much."""
    warn_frame_rms_px: float = 1.0
    """Warn when a frame's corner reprojection RMS exceeds this (px)."""
    unmeasured_dilation_sigma_factor: float = 10.0
    """With ``correct_dilation``, frames whose own dilation cannot be measured (markers
    too small for the inner border edges) get the scan's median and their corner
    standard errors multiplied by this in the bundle adjustment (needs
    ``weight_by_precision``)."""
    image_tone: Literal["linear", "srgb"] = "linear"
    """'srgb' linearises the grey levels with the sRGB curve before the edges are
    located (an alternative to ``correct_dilation`` when the tone curve is known to be
    sRGB; the video codec's filtering in encoded values leaves +0.09 % of scale);
    'linear' uses them as they are."""


@dataclass(frozen=True)
class SfmConfig(Checked):
    """Stage D: Structure-from-Motion with pycolmap."""

    RANGES: ClassVar[Ranges] = {
        "max_image_size": (64, 16384), "max_num_features": (64, 10**6),
        "sift_peak_threshold": (1e-6, 1), "sift_first_octave": (-1, 8),
        "blank_background_px": (-1, 10000), "sift_clahe": (0, 100), "pose_neighbours": (1, 100000),
        "corner_rounds": (1, 100), "min_registered_fraction": (0.01, 1),
        "max_alignment_residual_mm": (0.001, 10000), "max_camera_residual_mm": (0.001, 10000),
        "pose_check_px": (0, 1000), "max_pair_angle_deg": (1, 180), "corner_max_weight": (1, 10**6),
        "anchor_min_tags": (0, 1000), "anchor_max_rms_px": (0, 1000),
        "anchor_max_disagreement_mm": (0, 10000), "anchor_max_reprojection_px": (0, 1000),
        "keypoint_patch_half_mm": (0.1, 100), "seed": (0, 2**31 - 1)}

    max_image_size: int = 1600
    """SIFT extraction image size (longer side, px)."""
    max_num_features: int = 8192
    """SIFT features per image."""
    sift_peak_threshold: float = 0.0066667
    """SIFT detection threshold (COLMAP's default 0.02/3; lower finds more features on
    weakly textured skin)."""
    sift_first_octave: int = -1
    """First octave of the SIFT scale space: -1 (COLMAP's default) doubles the image first,
    which finds the finest features and takes most of the extraction time; 0 starts at the
    image's own resolution (large frames have features enough)."""
    blank_background_px: int = -1
    """SIFT sees the images with every pixel farther than this from the mask set to grey
    (COLMAP's CPU SIFT describes all the keypoints it finds and drops masked ones only
    afterwards: on a textured room that is most of the extraction time); -1 (the default;
    the ``video`` preset: 16) extracts from the images as they are. Matching, mapping and
    the dense stage use the real images. Where ``max_num_features`` was the limit, the
    freed budget adds keypoints inside the mask (ci frames: +9-17 %), which changes the
    models (see docs/stages/sfm.md)."""
    sift_clahe: float = 0.0
    """Clip limit of a CLAHE (8x8 tiles) on the grey levels SIFT reads; 0 = off. Dark or
    low-contrast skin gives SIFT almost no keypoints (ci tt-cylindrical: 14 per frame on the
    limb; CLAHE 2: 375), and without them no sparse points bound the limb."""
    matcher: Literal["exhaustive", "poses", "sequential"] = "poses"
    """exhaustive (all pairs), poses (pairs from marker-map view overlap) or sequential."""
    pose_neighbours: int = 20
    """Neighbours per image for the poses/sequential matchers."""
    mapper: Literal["incremental", "marker-poses"] = "incremental"
    """First mapping strategy: COLMAP's incremental mapper, or triangulation of the matches
    from the marker-map poses (with ``refine: markers`` the joint bundle adjustment with the
    marker corners then refines poses and points; no incremental registration). The other
    strategies stay as fallbacks."""
    corner_rounds: int = 3
    """refine: markers: at most this many bundle adjustments, each weighting the corners
    by the residuals before it; they end when the weight settles (within 25 %)."""
    min_registered_fraction: float = 0.8
    """A model registering fewer frames than this fraction is a failure."""
    max_alignment_residual_mm: float = 3.0
    """Median camera-centre residual allowed after Sim3 alignment to the marker frame."""
    max_camera_residual_mm: float = 10.0
    """After alignment, a frame this far from its marker-map pose is a misregistration
    and is dropped."""
    pose_check_px: float = 0.0
    """Verified matches farther than this (px, Sampson) from the epipolar geometry of the
    two frames' marker-map poses are dropped (0: keep all; e.g. 8 against marker
    look-alike matches, but on the ci synth scans it cost registered frames)."""
    max_pair_angle_deg: float = 60.0
    """poses matcher: only pair cameras whose viewing directions differ by less than this."""
    refine: Literal["markers", "anchor", "features"] = "markers"
    """After mapping and alignment to the marker frame: ``markers`` bundle-adjusts every
    pose and point together with the marker corners each frame saw (the map's corners
    held, weighted against the features by their residuals); ``anchor`` holds every
    frame with a reliable marker-map pose at that pose and adjusts the rest;
    ``features`` keeps the feature-only model."""
    corner_max_weight: int = 64
    """refine: markers: the most one corner observation may weigh against one feature
    observation."""
    anchor_min_tags: int = 1
    """refine: anchor: frames whose marker pose rests on fewer tags are refined by
    features instead."""
    anchor_max_rms_px: float = 1.0
    """Frames whose marker-map reprojection RMS exceeds this are refined by features."""
    anchor_max_disagreement_mm: float = 5.0
    """Frames whose aligned SfM centre lies farther than this from their marker-map
    centre (one of the two is wrong) are refined by features ..."""
    anchor_max_reprojection_px: float = 1.0
    """... unless their triangulated features reproject at the marker-map pose within
    this median error (px): then both poses explain the features (a low, grazing view
    with a hundred points on the plate) and the frame is held at its marker pose."""
    refine_keypoints: bool = False
    """After alignment, re-measure every track's keypoints against its most frontal view
    by patch alignment (ECC) through the local surface (a quadric fitted to the
    neighbouring points), then re-triangulate, before the ``refine`` adjustment (see
    :mod:`limbscan.sfm.keypoints`; ci tt-cylindrical limb points 0.26 -> 0.17 mm
    from the surface)."""
    keypoint_patch_half_mm: float = 3.5
    """Half size of the aligned patches on the surface (mm)."""
    init_pair: tuple[str, ...] = ()
    """Two frame names to start the first mapping attempt from (empty: COLMAP chooses)."""
    seed: int = 0
    """Random seed of COLMAP's mapper and RANSAC (same inputs give the same model)."""


@dataclass(frozen=True)
class DenseConfig(Checked):
    """Stage E: dense reconstruction."""

    RANGES: ClassVar[Ranges] = {
        "max_image_size": (64, 16384), "num_views": (2, 100000), "voxel_mm": (0.2, 20),
        "pairs_per_view": (1, 100), "pair_angle_max_deg": (1, 90), "carve_views": (0, 100000),
        "carve_votes": (1, 1000), "silhouette_margin_px": (0, 1000), "band_mm": (0.5, 1000),
        "z_min_mm": (-1000, 1000), "openmvs_resolution_level": (0, 8),
        "openmvs_max_resolution": (64, 65536)}

    backend: Literal["auto", "builtin", "openmvs"] = "auto"
    """Dense backend; auto picks OpenMVS when its binaries are on PATH."""
    max_image_size: int = 960
    """Depth maps are computed at this longer side (px)."""
    num_views: int = 40
    """Reference views that get a depth map."""
    voxel_mm: float = 1.0
    """TSDF voxel size (mm)."""
    pairs_per_view: int = 2
    """Built-in backend: stereo partners per reference view (one depth map each)."""
    pair_angle_max_deg: float = 30.0
    """Built-in backend: the widest triangulation angle (at the object centre) of a stereo
    pair; sparse frame sets (the ci preset) need wider pairs to see every side."""
    carve_views: int = 60
    """Built-in backend: views whose masks carve the silhouette hull."""
    carve_votes: int = 2
    """Built-in backend: a point is carved only when at least this many views put it
    outside their mask (one wrong mask cannot carve the limb away)."""
    silhouette_margin_px: float = 1.0
    """Built-in backend: masks are grown by this many pixels before carving."""
    band_mm: float = 12.0
    """Built-in backend: depth of the fusion band inside the silhouette hull (mm)."""
    z_min_mm: float = -2.0
    """The volume is cut at this height (mm, marker frame); the base below is dropped."""
    openmvs_resolution_level: int = 1
    """OpenMVS --resolution-level (each level halves the image size)."""
    openmvs_max_resolution: int = 2560
    """OpenMVS --max-resolution (px)."""


@dataclass(frozen=True)
class SmoothConfig(Checked):
    """Stage F: clean-up and surface-preserving smoothing."""

    RANGES: ClassVar[Ranges] = {
        "iterations": (0, 10000), "angle_deg": (1, 180), "min_component_fraction": (0, 1),
        "max_hole_edges": (0, 10**7), "base_margin_mm": (0, 1000), "refine_edge_mm": (0.01, 1000),
        "restore_radius_mm": (0.01, 1000)}

    iterations: int = 20
    """Iterations of surface-preserving Laplacian smoothing (paper: 20)."""
    angle_deg: float = 90.0
    """Maximum normal angle (degrees) of the smoothing (paper: 90)."""
    min_component_fraction: float = 0.05
    """Connected pieces smaller than this fraction of the faces are removed."""
    max_hole_edges: int = 200
    """Holes bounded by at most this many edges are closed."""
    base_margin_mm: float = 1.0
    """Everything below this height above the marker plane is removed."""
    refine_edge_mm: float | None = None
    """Before smoothing, split edges longer than this (mm; midpoint subdivision, the
    surface does not move): the Laplacian's shrinkage grows with the square of the edge
    length. None keeps the dense mesh's tessellation (the shrinkage is undone by
    ``restore_radius_mm``; refining also weakens the smoothing of the noise)."""
    restore_radius_mm: float | None = 2.0
    """After smoothing, move every vertex back along its normal by the low-pass (screened
    Poisson filter of this radius, mm) of the smoothing's normal displacement: the
    Laplacian's shrinkage of curved skin is a slowly varying bias and is undone, the
    noise it removed varies over a few edges and stays removed. None: the paper's
    filter alone."""


@dataclass(frozen=True)
class MeasureConfig(Checked):
    """Stage measure: ROI, volume, perimeters."""

    RANGES: ClassVar[Ranges] = {"n_slices": (1, 1000), "level_step_mm": (5, 500),
                                "aop_slice_mm": (0.5, 100), "aop_spokes": (8, 3600)}

    n_slices: int = 10
    """Axial slices at the centres of equal intervals of the ROI."""
    axis: Literal["base-normal", "principal"] = "base-normal"
    """Limb axis: the marker-plane normal, or the principal axis of the mesh."""
    level_step_mm: float = 50.0
    """Without ``roi.levels`` in scan.yaml: levels at the ROI's proximal reference and
    every this many mm distal of it (a transtibial measuring form's 5 cm steps)."""
    aop_slice_mm: float = 5.0
    """Slice spacing of ``result/limb.aop`` (mm, from the distal end)."""
    aop_spokes: int = 120
    """Spokes (radii) per slice of ``result/limb.aop`` (120: every 3 degrees; the spokes'
    inscribed polygon loses 0.05 % of the volume, 72 spokes (AmpScan's default) 0.13 %)."""


@dataclass(frozen=True)
class RuntimeConfig(Checked):
    """Execution settings (not part of stage hashes). The thread count can change a result
    slightly: COLMAP's multi-threaded matching and bundle adjustment sum in another order
    (tt-conical ci: final Hausdorff 1.06 mm from a 2-thread SfM model, 0.97 mm from 1)."""

    RANGES: ClassVar[Ranges] = {"threads": (0, 1024)}

    threads: int = 0
    """Threads for COLMAP, ffmpeg, ONNX Runtime and OpenMP work; 0: one per CPU core
    (SIFT extraction of 134 1080p frames: 312 s on 1 thread, 176 s on 2)."""

    def n_threads(self) -> int:
        """``threads``, with 0 resolved to the machine's CPU count."""
        return self.threads if self.threads > 0 else max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class PipelineConfig:
    """The whole pipeline's configuration."""

    frames: FramesConfig = field(default_factory=FramesConfig)
    masks: MasksConfig = field(default_factory=MasksConfig)
    markers: MarkersConfig = field(default_factory=MarkersConfig)
    sfm: SfmConfig = field(default_factory=SfmConfig)
    dense: DenseConfig = field(default_factory=DenseConfig)
    smooth: SmoothConfig = field(default_factory=SmoothConfig)
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)


# --------------------------------------------------------------------------- loading


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 2, 4, 4, 4
_REPR.maxstring, _REPR.maxother = 40, 40


def _short(value: Any) -> str:
    """A value as an error message shows it: short, however big the value."""
    return _REPR.repr(value)


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it (tuples for lists)."""
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, got {_short(value)}")
        return overlay(tp(), value, source, prefix=f"{key}.")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{source}: '{key}' must be one of {_type_name(tp)}, got {_short(value)}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:           # X | None: X's own error says what is wrong
            return _coerce(value, options[0], key, source)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{source}: '{key}' has the wrong type: got {_short(value)}")
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{source}: '{key}' must be a list, got {_short(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{source}: '{key}' must have {len(args)} items, got {_short(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]", source) for i, (v, a) in
                     enumerate(zip(value, args, strict=True)))
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: '{key}' must be a mapping, got {_short(value)}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{key}' must be true or false, got {_short(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{key}' must be an integer, got {_short(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: '{key}' must be a number, got {_short(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{source}: '{key}' must be a finite number, got {_short(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{key}' must be a string, got {_short(value)}")
        return value
    if tp is Any:
        return value
    raise ConfigError(f"{source}: '{key}' has an unsupported type {tp!r}")


def overlay(base: T, data: dict[str, Any], source: str, prefix: str = "") -> T:
    """Return ``base`` (a dataclass instance) with ``data`` laid over it, strictly."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at '{prefix or 'top level'}'")
    cls = type(base)
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: unknown key '{full}' (known: {known})")
        tp = hints[key]
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = overlay(current, value, source, prefix=f"{full}.")
        else:
            changes[key] = _coerce(value, tp, full, source)
    try:
        return dataclasses.replace(base, **changes)  # type: ignore[type-var]
    except RangeError as exc:
        raise ConfigError(f"{source}: '{prefix}{exc.key}' {exc.reason}",
                          f"give '{prefix}{exc.key}' a value in that range") from exc


def from_dict(cls: type[T], data: dict[str, Any] | None, source: str) -> T:
    """Build ``cls`` from defaults with ``data`` laid over them."""
    return overlay(cls(), data or {}, source)


def preset_dir() -> Path:
    """Folder of the preset YAMLs: the ``presets/`` shipped inside the package (a wheel
    installed anywhere has them), or ``$LIMBSCAN_CONFIG_DIR`` to try edited presets."""
    env = os.environ.get("LIMBSCAN_CONFIG_DIR")
    if env:
        return Path(env)
    return Path(str(resources.files("limbscan") / "presets"))


def preset_path(name: str) -> Path:
    """Path of a shipped preset YAML."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (known: {', '.join(PRESETS)})")
    return preset_dir() / f"{name}.yaml"


def load_preset(name: str) -> PipelineConfig:
    path = preset_path(name)
    return from_dict(PipelineConfig, load_yaml(path), str(path))


def build_config(
    preset: str,
    scan_overrides: dict[str, Any] | None = None,
    scan_source: str = "scan.yaml",
    config_file: Path | None = None,
) -> PipelineConfig:
    """Defaults < preset < scan.yaml ``config:`` < ``--config FILE``."""
    cfg = load_preset(preset)
    if scan_overrides:
        cfg = overlay(cfg, scan_overrides, f"{scan_source} (config:)")
    if config_file is not None:
        cfg = overlay(cfg, load_yaml(config_file), str(config_file))
    return cfg


def to_dict(obj: Any) -> Any:
    """Plain, JSON-ready dict of a config dataclass (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj
