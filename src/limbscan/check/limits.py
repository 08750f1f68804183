"""The check's limits: each one either a pipeline config value it comes from (so the check
judges a capture by what the run will need of it) or a fixed constant with its reason."""

from __future__ import annotations

from dataclasses import dataclass

from limbscan.config import PipelineConfig

MAX_EDGE_BLUR_PX = 1.5
"""A frame is out of focus (or smeared) when its markers' outer edges are blurred by more
than this sigma (full-frame px). The marker stage's photo conditions (docs/stages/markers.md,
20 mm markers of about 55 px): under a 1 px defocus (edges of about 1.1 px with the render's
own spread) the scale stays within 0.04 % and every image fits the map within 1 px; under a
2 px defocus the scale is 0.8 % off, 9 of 30 stills fit the map and the stage warns."""

ENVELOPE_S = 5.0
"""The sharpness a steady frame has at a point of the path: the 90th percentile of the
scores within this many seconds around it (long enough to hold sharp frames around a
shaky second, short enough to follow the scene's texture as the camera moves)."""

ENVELOPE_QUANTILE = 0.9

DETECT_FRAMES = 240
"""Frames the markers are detected in: the sharpest frame of each of this many equal slots
of a video (2 a second for 2 minutes: 4-5 degrees apart on a ring walked in 40 s)."""

EXPOSURE_CLIP_FRACTION = 0.05
"""A frame with more than this fraction of its pixels at 250 or above is overexposed:
blown-out skin has no texture to match (5 % of a 1080p frame is about a quarter of a limb
that fills a fifth of it)."""

EXPOSURE_DARK_MEAN = 40.0
"""A frame whose mean grey level is below this (of 255) is underexposed: the sensor noise
then dominates the skin texture the matching reads."""

EXPOSURE_BRIGHT_MEAN = 215.0
"""A frame whose mean grey level is above this is washed out."""

ELEVATION_BANDS: tuple[tuple[float, float, str], ...] = (
    (-90.0, 30.0, "low"), (30.0, 50.0, "eye level"), (50.0, 90.0, "high"))
"""Elevation bands of the camera seen from the base centre (degrees above the base plane).
The README's three rings at about half a metre, aimed at the middle of the limb, lie at
about 20, 38 and 58 degrees from the base centre."""

BAND_WORDS = {"low": "at a lower angle (camera at the height of the base)",
              "eye level": "at eye level with the limb",
              "high": "from above (camera high, looking down)"}


@dataclass(frozen=True)
class CheckLimits:
    """The pipeline config values the check applies (defaults: the config's defaults)."""

    pair_angle_deg: float = 30.0
    """``dense.pair_angle_max_deg``: the dense stage triangulates from view pairs at most this
    far apart (angle at the object centre), so a side whose nearest views are further apart
    gets no stereo pair facing it: the widest azimuth gap allowed."""
    min_usable_fraction: float = 0.8
    """``sfm.min_registered_fraction``: the sfm stage fails when fewer of the selected frames
    register; blurred, badly exposed or marker-less stretches over the rest of the video
    would be the frames that do not."""
    sharp_ratio: float = 0.6
    """``frames.window_min_ratio``: stage A keeps a frame only when it reaches this fraction
    of the sharpest frame near it; a frame under this fraction of the steady sharpness
    (:data:`ENVELOPE_S`) is blurred."""
    target_frames: int = 150
    """``frames.target_frames``: stage A keeps the sharpest frame of each of this many equal
    slots; a blurred run as long as a slot leaves that slot without a sharp frame."""
    min_marker_px: float = 8.0
    """``markers.min_marker_px``: detections with a shorter side (px, full frame) are
    rejected; a median marker under twice this is advice to film closer."""
    analysis_side: int = 960
    """``dense.max_image_size``: the frames are analysed at the dense stage's resolution."""
    score_width: int = 480
    """``frames.score_width``: the sharpness score is stage A's, at this width."""
    marker_ids: tuple[int, ...] = ()
    """``markers.marker_ids``: the ids printed on the base (empty: any of the dictionary)."""

    @classmethod
    def from_config(cls, config: PipelineConfig) -> CheckLimits:
        return cls(pair_angle_deg=config.dense.pair_angle_max_deg,
                   min_usable_fraction=config.sfm.min_registered_fraction,
                   sharp_ratio=config.frames.window_min_ratio,
                   target_frames=config.frames.target_frames,
                   min_marker_px=config.markers.min_marker_px,
                   analysis_side=config.dense.max_image_size,
                   score_width=config.frames.score_width,
                   marker_ids=tuple(config.markers.marker_ids))

    def describe(self) -> dict[str, object]:
        """The limits with the config keys and constants they come from (for the JSON)."""
        return {
            "max_azimuth_gap_deg": {"value": self.pair_angle_deg,
                                    "from": "dense.pair_angle_max_deg"},
            "min_usable_fraction": {"value": self.min_usable_fraction,
                                    "from": "sfm.min_registered_fraction"},
            "sharp_ratio": {"value": self.sharp_ratio, "from": "frames.window_min_ratio"},
            "slot_frames": {"value": self.target_frames, "from": "frames.target_frames"},
            "min_marker_px": {"value": self.min_marker_px, "from": "markers.min_marker_px"},
            "analysis_side_px": {"value": self.analysis_side, "from": "dense.max_image_size"},
            "max_edge_blur_px": {"value": MAX_EDGE_BLUR_PX, "from": "docs/stages/markers.md"},
            "overexposed_fraction": {"value": EXPOSURE_CLIP_FRACTION, "from": "constant"},
            "dark_mean": {"value": EXPOSURE_DARK_MEAN, "from": "constant"},
            "bright_mean": {"value": EXPOSURE_BRIGHT_MEAN, "from": "constant"},
        }
