"""Stage C's outputs: the marker map, camera poses and corner observations as the
records the work folder stores (marker frame, mm), the report with its quality warnings."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from limbscan.config import MarkersConfig
from limbscan.markers.frames import Detections
from limbscan.markers.geometry import FrameObservations
from limbscan.markers.map import MarkerMap
from limbscan.markers.optimise import MapSolution
from limbscan.markers.solve import ScanMap, planarity_rms_mm
from limbscan.records import MarkerMapRecord, MarkerObservations, MarkerPose, TagObservation, TagPose


def map_record(m: MarkerMap) -> MarkerMapRecord:
    """The map as stage C hands it on (``03_markers/map.json``)."""
    return MarkerMapRecord(m.size_mm, {i: TagPose(m.tag_corners(i), m.tags[i][:3, :3],
                                                  m.tags[i][:3, 3]) for i in sorted(m.tags)})


def camera_poses(m: MarkerMap, sol: MapSolution, observations: dict[str, FrameObservations],
                 sigmas: dict[str, dict[int, float]]) -> dict[str, MarkerPose]:
    """Every posed frame's marker-map pose, with the tags and residuals behind it
    (``03_markers/cameras.json``)."""
    poses = {}
    for name in sorted(m.cameras):
        T = m.cameras[name]
        poses[name] = MarkerPose(
            T[:3, :3], T[:3, 3],
            n_tags=sum(1 for i in observations[name] if i in m.tags
                       and (name, i) in sol.residuals.per_observation),
            rms_px=sol.residuals.frame_rms(name),
            edge_sigma_px=float(np.median([sigmas[name][i] for i in observations[name]
                                           if i in sigmas.get(name, {})] or [0.0])))
    return poses


def observation_records(m: MarkerMap, sol: MapSolution,
                        observations: dict[str, FrameObservations],
                        sigmas: dict[str, dict[int, float]]) -> MarkerObservations:
    """The corner observations the map was solved from (pinhole pixels of the frames' K,
    OpenCV convention, outline dilation removed), per posed frame and tag, with the
    corners' standard error: stage D adds them to its bundle adjustment
    (``03_markers/observations.json``)."""
    return {name: {i: TagObservation(np.asarray(c, np.float64),
                                     float(sigmas.get(name, {}).get(i, 0.0)))
                   for i, c in sorted(observations[name].items())
                   if i in m.tags and (name, i) in sol.residuals.per_observation}
            for name in sorted(m.cameras)}


def build_report(m: MarkerMap, sol: MapSolution, frames: list[Path],
                 observations: dict[str, FrameObservations],
                 detection_rejects: dict[str, list[dict[str, Any]]], free_sides: dict[int, float],
                 dictionary: str, camera_source: str) -> dict[str, Any]:
    res = sol.residuals
    frame_rms = {n: res.frame_rms(n) for n in m.cameras}
    corners = np.concatenate([m.tag_corners(i) for i in sorted(m.tags)])
    sides = np.array(list(free_sides.values()))
    rejected = {}
    for p in frames:
        if not observations.get(p.name):
            rej = detection_rejects.get(p.name, [])
            rejected[p.name] = (f"all {len(rej)} detections rejected: "
                                f"{'; '.join(sorted({r['reason'] for r in rej}))}" if rej
                                else "no markers detected")
    rejected.update({n: r for n, r in sol.rejected_frames.items()
                     if n not in m.cameras and n in observations})
    for n in observations:
        if observations[n] and n not in m.cameras and n not in rejected:
            rejected[n] = "too few tags"
    return {
        "dictionary": dictionary,
        "size_mm": m.size_mm,
        "intrinsics": camera_source,
        "frames": len(frames),
        "frames_used": len(m.cameras),
        "frames_rejected": dict(sorted(rejected.items())),
        "tags_found": sorted({i for t in observations.values() for i in t}),
        "tags_mapped": sorted(m.tags),
        "tags_dropped": {str(i): r for i, r in sorted(sol.dropped_tags.items())},
        "detections_rejected": detection_rejects,
        "observations_dropped": [{"frame": d.frame, "tag": d.tag, "rms_px": round(d.rms_px, 3),
                                  "limit_px": round(d.limit_px, 3), "reason": d.reason}
                                 for d in sol.dropped_observations],
        "observations_readmitted": sol.readmitted,
        "noise_px": res.noise_px(),
        "overall_rms_px": res.overall_rms(),
        "frame_rms_px": {"median": float(np.median(list(frame_rms.values()))),
                         "max": float(max(frame_rms.values())),
                         "per_frame": {n: round(e, 4) for n, e in sorted(frame_rms.items())}},
        "tags": {str(i): {"observations": sum(1 for (_, j) in res.per_observation if j == i),
                          "rms_px": round(res.tag_rms(i), 4),
                          "free_side_mm": round(free_sides[i], 4) if i in free_sides else None}
                 for i in sorted(m.tags)},
        "planarity_rms_mm": planarity_rms_mm(m),
        "planarity_max_mm": float(np.max(np.abs(corners[:, 2]))),
        "scale_consistency": {
            "description": "side lengths of the tags re-triangulated freely from the optimised cameras",
            "tags": len(sides),
            "mean_side_mm": float(sides.mean()) if len(sides) else None,
            "std_side_mm": float(sides.std()) if len(sides) else None,
            "relative_spread_percent": float(100 * sides.std() / sides.mean()) if len(sides) else None,
            "mean_error_percent": float(100 * (sides.mean() / m.size_mm - 1)) if len(sides) else None,
        },
    }


def quality_warnings(report: dict[str, Any], cfg: MarkersConfig) -> list[str]:
    """What in a solved map says its scale cannot be trusted to the usual 0.05 %."""
    out = []
    spread = report["scale_consistency"]["relative_spread_percent"]
    per_frame = report["frame_rms_px"]["per_frame"]
    worst = max(per_frame, key=per_frame.get) if per_frame else None
    over = [n for n, e in per_frame.items() if e > cfg.warn_frame_rms_px]
    if spread is not None and spread > cfg.warn_side_spread_percent:
        out.append(f"the markers' corners disagree: their sides re-triangulated freely spread by "
                   f"{spread:.2f} % (over {cfg.warn_side_spread_percent} %), so the scale is uncertain by "
                   "about as much; markers blurred, too small in the image or not flat: refocus on the "
                   "base, film closer or print larger markers")
    if worst is not None and over:
        out.append(f"{len(over)} frame(s) fit the marker map worse than {cfg.warn_frame_rms_px} px "
                   f"(worst {per_frame[worst]:.2f} px, {worst}): blurred or moving markers, or "
                   "intrinsics that do not fit this camera (check camera.yaml)")
    return out


def markers_report(sm: ScanMap, found: Detections, frames: list[Path], extra_names: set[str],
                   dilation_report: dict[str, Any] | None, dictionary: str, camera_source: str,
                   cfg: MarkersConfig) -> dict[str, Any]:
    """The stage's report: :func:`build_report` with the extra marker frames found and
    used, the outline dilation and the :func:`quality_warnings`."""
    report = build_report(sm.map, sm.solution, frames, found.observations, found.rejects, sm.free_sides,
                          dictionary, camera_source)
    report["marker_frames"] = {"found": len(extra_names),
                               "used": sum(1 for n in sm.solution.map.cameras if n in extra_names)}
    report["outline_dilation"] = dilation_report
    report["outline_dilation_per_frame_px"] = {n: round(v, 4) for n, v in sorted(found.dilations.items())}
    report["warnings"] = quality_warnings(report, cfg)
    return report
