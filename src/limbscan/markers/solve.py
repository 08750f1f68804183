"""The scan's marker map from its detections, under the stage's settings.

Keeps the frames that see enough tags, checks that there are enough of them and that
their tags form one connected map, weights the corners, solves the map (the extra
marker frames join the solve, not the outputs) and keeps the cameras of the selected
frames.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limbscan.config import MarkersConfig
from limbscan.errors import StageError
from limbscan.markers.frames import Detections
from limbscan.markers.geometry import FrameObservations
from limbscan.markers.map import MarkerMap, seed_images, tag_groups
from limbscan.markers.optimise import MapSolution, free_side_lengths, solve_map

log = logging.getLogger(__name__)

START_IMAGES = 3
"""Start images a bent map is solved from before the stage gives up."""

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
    sol = solve_flat(solve_obs, K, size_mm, cfg, ba_sigmas if cfg.weight_by_precision else None)
    full = sol.map
    m = MarkerMap(full.size_mm, full.tags, {n: T for n, T in full.cameras.items() if n in selected})
    if len(m.cameras) < cfg.min_frames:
        raise StageError(STAGE, f"only {len(m.cameras)} of {len(frames)} frames fit the marker map "
                                f"(need {cfg.min_frames}); overall RMS {sol.residuals.overall_rms():.2f} px",
                         "check camera.yaml (intrinsics of this camera) and markers.size_mm; "
                         "reject reasons are in the log")

    free_sides = free_side_lengths(full, solve_obs, K)
    return ScanMap(m, sol, usable, free_sides)


def planarity_rms_mm(m: MarkerMap) -> float:
    """RMS distance (mm) of the tags' corners from the markers' plane (z = 0 of the marker
    frame the solved map is in)."""
    if not m.tags:
        return 0.0
    corners = np.concatenate([m.tag_corners(i) for i in sorted(m.tags)])
    return float(np.sqrt(np.mean(corners[:, 2] ** 2)))


def solve_flat(observations: Mapping[str, FrameObservations], K: np.ndarray, size_mm: float,
               cfg: MarkersConfig, sigmas: Mapping[str, Mapping[int, float]] | None) -> MapSolution:
    """:func:`solve_map` of a flat base: a map bent beyond ``cfg.max_planarity_rms_mm`` is
    solved again from the next start images; the flattest is kept, and a
    :class:`StageError` says so when even that one is bent."""
    tries: list[tuple[float, MapSolution]] = []
    seeds: list[str | None] = [None, *seed_images(observations)[1:START_IMAGES]]
    for k, seed in enumerate(seeds):
        if k:
            log.warning("marker map bent: corners %.3f mm RMS off their plane (limit %g mm); solving it "
                        "again from another start image", tries[-1][0], cfg.max_planarity_rms_mm)
        sol = solve_map(observations, K, size_mm, cfg.loss, cfg.loss_scale_px, cfg.max_observation_rms_px,
                        cfg.max_frame_rms_px, cfg.min_tag_frames, sigmas, cfg.outlier_noise_factor, seed=seed)
        flat = planarity_rms_mm(sol.map)
        tries.append((flat, sol))
        if cfg.max_planarity_rms_mm <= 0 or flat <= cfg.max_planarity_rms_mm:
            break
    flat, best = min(tries, key=lambda t: t[0])
    if cfg.max_planarity_rms_mm > 0 and flat > cfg.max_planarity_rms_mm:
        sides = np.array(list(free_side_lengths(best.map, observations, K).values()))
        spread = float(100 * sides.std() / sides.mean()) if len(sides) > 1 else 0.0
        blurred = ""
        if spread > cfg.warn_side_spread_percent:
            blurred = (f"refocus on the base, film closer or print larger markers (the tags' sides "
                       f"spread by {spread:.2f} %, their corners disagree); or ")
        raise StageError(STAGE, f"the marker map is bent: its corners lie {flat:.2f} mm RMS off their plane "
                                f"(limit {cfg.max_planarity_rms_mm:g} mm) after {len(tries)} solves, so its "
                                "scale cannot be trusted",
                         f"{blurred}calibrate the camera (limbscan calibrate: camera.yaml's intrinsics and "
                         "distortion must be this camera's at this zoom and focus); if the markers are not "
                         "on one flat surface, set markers.max_planarity_rms_mm: 0")
    return best
