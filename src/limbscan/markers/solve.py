"""The scan's marker map from its detections, under the stage's settings.

Keeps the frames that see enough tags, checks that there are enough of them and that
their tags form one connected map, weights the corners, solves the map (the extra
marker frames join the solve, not the outputs) and keeps the cameras of the selected
frames.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limbscan.config import MarkersConfig
from limbscan.errors import StageError
from limbscan.markers.frames import Detections
from limbscan.markers.geometry import FrameObservations
from limbscan.markers.map import MarkerMap, tag_groups
from limbscan.markers.optimise import MapSolution, free_side_lengths, solve_map

STAGE = "markers"


@dataclass
class ScanMap:
    """A scan's solved marker map."""

    map: MarkerMap
    """The map with the cameras of the selected frames only (the ones the later stages read)."""
    solution: MapSolution
    """The whole solve, extra marker frames included."""
    usable: dict[str, FrameObservations]
    """The observations of the selected frames that see enough tags."""
    free_sides: dict[int, float]
    """Side (mm) of every tag re-triangulated freely from the optimised cameras."""


def solve(found: Detections, extra_obs: Mapping[str, FrameObservations], frames: Sequence[Path],
          K: np.ndarray, size_mm: float, dictionary: str, cfg: MarkersConfig) -> ScanMap:
    """The marker map of the selected ``frames`` (their observations in ``found``) and the
    extra marker frames (``extra_obs``), of tags of side ``size_mm`` from ``dictionary``;
    a :class:`~limbscan.errors.StageError` when it cannot be trusted."""
    observations, sigmas, dilations = found.observations, found.sigmas, found.dilations
    selected = {p.name for p in frames}
    usable = {n: t for n, t in observations.items() if len(t) >= cfg.min_tags_per_frame}
    if len(usable) < cfg.min_frames:
        raise StageError(STAGE, f"markers ({dictionary}) seen in only {len(usable)} of {len(frames)} "
                                f"frames, need at least {cfg.min_frames}",
                         "film so that the marker base stays in view, or lower markers.min_frames")
    groups = tag_groups(usable)
    if len(groups) > 1:
        desc = " and ".join(str(g) for g in groups[:3])
        raise StageError(STAGE, f"the marker map does not connect: tag groups {desc} are never seen "
                                "together in one frame",
                         "add views that show neighbouring tags of different groups together")

    ba_sigmas = sigmas
    if cfg.correct_dilation and dilations:
        # the frames given the scan's median dilation carry the least certain scale
        f = cfg.unmeasured_dilation_sigma_factor
        ba_sigmas = {n: (t if n in dilations else {i: v * f for i, v in t.items()})
                     for n, t in sigmas.items()}
    # the extra marker frames only sharpen the map: they join the solve, not the outputs
    solve_obs = {**usable, **{n: t for n, t in extra_obs.items() if len(t) >= cfg.min_tags_per_frame}}
    sol = solve_map(solve_obs, K, size_mm, cfg.loss, cfg.loss_scale_px,
                   cfg.max_observation_rms_px, cfg.max_frame_rms_px, cfg.min_tag_frames,
                   ba_sigmas if cfg.weight_by_precision else None)
    full = sol.map
    m = MarkerMap(full.size_mm, full.tags, {n: T for n, T in full.cameras.items() if n in selected})
    if len(m.cameras) < cfg.min_frames:
        raise StageError(STAGE, f"only {len(m.cameras)} of {len(frames)} frames fit the marker map "
                                f"(need {cfg.min_frames}); overall RMS {sol.residuals.overall_rms():.2f} px",
                         "check camera.yaml (intrinsics of this camera) and markers.size_mm; "
                         "reject reasons are in the log")

    free_sides = free_side_lengths(full, solve_obs, K)
    return ScanMap(m, sol, usable, free_sides)
