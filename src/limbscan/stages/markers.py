"""Stage C `markers`: the ArUco marker map that gives the scan its millimetres.

Reads the frames of stage A and their intrinsics, detects the markers of the base,
builds and jointly optimises the tag map and camera poses (:mod:`limbscan.markers`)
and writes, in the marker frame (mm): ``map.json``, ``cameras.json``,
``report.json`` and a top view ``map.png``. Stage A's extra marker frames
(``frames.marker_frames``) join the optimisation; ``cameras.json`` and
``observations.json`` hold the selected frames only, the ones the later stages read.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig
from limbscan.errors import StageError
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.logs import progress
from limbscan.markers.detect import MarkerDetector
from limbscan.markers.frames import detect_all, fill_dilation, suggest_dictionary
from limbscan.markers.plot import plot_map
from limbscan.markers.report import camera_poses, map_record, markers_report, observation_records
from limbscan.markers.solve import solve
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)

STAGE = "markers"


def _read_frames(paths: list[Path], camera: CameraIntrinsics, camera_path: Path,
                 ) -> Iterator[tuple[str, np.ndarray]]:
    """Each frame's name and grey image, checked against the intrinsics' image size."""
    for path in progress(paths, "detecting markers"):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise StageError(STAGE, f"cannot read frame {path}", "rerun the frames stage (--from frames)")
        h, w = img.shape
        if (w, h) != (camera.width, camera.height):
            raise StageError(STAGE, f"intrinsics in {camera_path} are for {camera.width}x{camera.height} "
                                    f"but frame {path.name} is {w}x{h}",
                             "give camera.yaml the width/height of the images it was calibrated on "
                             "(then rerun --from frames)")
        yield path.name, img


def map_markers(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.markers
    spec = scan_input.info.markers
    frames = scan.frame_paths()
    extra_frames = scan.marker_frame_paths()
    if not frames:
        raise StageError(STAGE, f"no frames in {scan.frames_dir}",
                         "run the frames stage first (--from frames)")
    camera = scan.load_frames_camera()
    camera_path = scan.frames_camera
    if camera is None:
        camera, camera_path = scan_input.camera, scan_input.camera_yaml
    detector = MarkerDetector(spec.dictionary, cfg.marker_ids or None, cfg.min_marker_px,
                              correct_dilation=cfg.correct_dilation, tone=cfg.image_tone,
                              inner_edge=cfg.dilation_edge,
                              dilation_per_tag=cfg.dilation_per_tag,
                              common_level=cfg.common_level)

    found = detect_all(_read_frames(frames + extra_frames, camera, camera_path), detector, camera)
    observations = found.observations
    dilation_report = fill_dilation(observations, found.dilations, camera) if cfg.correct_dilation else None
    selected = {p.name for p in frames}
    extra_names = {p.name for p in extra_frames} - selected
    extra_obs = {n: observations.pop(n) for n in extra_names}

    n_seen = sum(1 for t in observations.values() if t)
    if n_seen == 0:
        other = suggest_dictionary(frames, spec.dictionary)
        hint = (f"the frames show {other} markers: set markers.dictionary: {other} in scan.yaml" if other
                else "check markers.dictionary in scan.yaml and that the base with its markers is in view")
        raise StageError(STAGE, f"no {spec.dictionary} markers found in any of the {len(frames)} frames "
                                f"in {scan.frames_dir}", hint)
    sm = solve(found, extra_obs, frames, camera.K, spec.size_mm, spec.dictionary, cfg)
    m = sm.map

    scan.save_marker_map(map_record(m))
    scan.save_marker_poses(camera_poses(m, sm.solution, sm.usable, found.sigmas))
    scan.save_marker_observations(observation_records(m, sm.solution, sm.usable, found.sigmas))
    report = markers_report(sm, found, frames, extra_names, dilation_report, spec.dictionary,
                            str(camera_path), cfg)
    for w in report["warnings"]:
        log.warning("%s", w)
    scan.save_report(STAGE, report)
    scan.save_plot(scan.markers_plot, plot_map(m))
    log.info("marker map: %d tags, %d/%d frames (and %d/%d marker frames), RMS %.3f px, "
             "planarity %.3f mm", len(m.tags), len(m.cameras), len(frames),
             report["marker_frames"]["used"], len(extra_names), report["overall_rms_px"],
             report["planarity_rms_mm"])
    return {"tags": len(m.tags), "frames_used": len(m.cameras), "frames": len(frames),
            "marker_frames_used": report["marker_frames"]["used"],
            "rms_px": round(report["overall_rms_px"], 4),
            "side_spread_percent": report["scale_consistency"]["relative_spread_percent"]}
