"""Stage B `masks`: one mask per frame covering the limb and its marker base.

The ArUco markers give a prior for each frame: the base outline, and the prism over
it up to ``masks.max_height_mm`` that bounds the object. The stage runs after stage C
(``03_markers``): with ``masks.prior: map`` every marker of the map is projected with
the frame's pose, so a frame that sees two markers low down is bounded as well as one
that sees the whole ring; frames stage C did not pose use the markers detected in
them. The segmentation backend (an offline ONNX salient-object model, or GrabCut with
no weights) runs on the crop around that prism; the component(s) standing on the base
are kept and holes are filled. The masks of the posed frames are then cut to their
common visual hull (``masks.hull_votes``). Masks are ``02_masks/masks/<frame name>``,
255 = object, 0 = ignore. :func:`limbscan.masks.export.export_masks_colmap` and
:func:`limbscan.masks.export.export_masks_openmvs` expose the same files under COLMAP's
and OpenMVS's names. The library is :mod:`limbscan.masks`.
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np

from limbscan.config import PipelineConfig
from limbscan.errors import StageError
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.logs import progress
from limbscan.masks.grabcut import segment_frame
from limbscan.masks.hull import cut_to_hull
from limbscan.masks.onnx import describe_model, load_segmenter
from limbscan.masks.prior import aruco_detector, frame_prior
from limbscan.masks.quality import contact_sheet, mask_report
from limbscan.records import MarkerPose
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)


def _frames_camera(scan: ScanFolder, scan_input: ScanInput, size: tuple[int, int]
                   ) -> CameraIntrinsics:
    cam = scan.load_frames_camera() or scan_input.camera
    if (cam.width, cam.height) != size:
        cam = cam.scaled(*size)
    return cam


def _marker_map(scan: ScanFolder, config: PipelineConfig
                ) -> tuple[dict[str, MarkerPose], list[np.ndarray], float]:
    """Stage C's frame poses and marker corners for ``masks.prior: map`` (empty when the
    prior is per frame, or when stage C has not run: every frame then uses its own
    markers)."""
    cfg = config.masks
    if not cfg.use_markers or cfg.prior != "map":
        return {}, [], 0.0
    if not scan.has_marker_map():
        log.info("masks: no marker map (%s): priors from each frame's markers",
                 scan.marker_map)
        return {}, [], 0.0
    marker_map = scan.load_marker_map()
    return scan.load_marker_poses(), list(marker_map.corners.values()), marker_map.size_mm


def segment(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    """Stage B: a mask per frame, a report and a contact sheet."""
    cfg = config.masks
    frames = scan.frame_paths()
    if not frames:
        raise StageError("masks", f"no frames in {scan.frames_dir}", "run the frames stage first")
    model = load_segmenter(config)
    detector = aruco_detector(scan_input.info.markers.dictionary) if cfg.use_markers else None
    poses, map_corners, size_mm = _marker_map(scan, config)
    scan.masks_dir.mkdir(parents=True, exist_ok=True)
    cam: CameraIntrinsics | None = None
    records: list[dict[str, Any]] = []
    masks: list[np.ndarray] = []
    for frame in progress(frames, "segmenting frames"):
        image = cv2.imread(str(frame), cv2.IMREAD_COLOR)
        if image is None:
            raise StageError("masks", f"frame {frame} cannot be read",
                             "re-run the frames stage (limbscan run --from frames --force)")
        h, w = image.shape[:2]
        if cam is None or (cam.width, cam.height) != (w, h):
            cam = _frames_camera(scan, scan_input, (w, h))
        prior, source = frame_prior(image, cam.K, cam.dist, cfg, poses.get(frame.name),
                                    map_corners, size_mm, detector,
                                    scan_input.info.markers.size_mm, config.markers.marker_ids)
        result = segment_frame(image, cfg, prior, model)
        masks.append(result.mask)
        records.append({"frame": frame.name, "prior": source, "markers": result.markers,
                        "flags": list(result.flags)})
    hull = cut_to_hull(masks, records, poses, map_corners, cam, cfg)
    for frame, mask in zip(frames, masks, strict=True):
        scan.save_mask(frame, mask)
    report = mask_report(records, masks, cfg, describe_model(model), hull)
    flagged, empty = report["flagged"], report["empty"]
    scan.save_report("masks", report)
    contact_sheet(scan.masks_contact_sheet, frames, masks,
                  [f"{f.stem[6:]} {','.join(r['flags'])}" for f, r in zip(frames, records,
                                                                          strict=True)])
    if len(empty) == len(records):
        raise StageError("masks", f"every mask is empty ({len(records)} frames)",
                         "check that the limb and the marker base are in view, or try "
                         "masks.backend: grabcut")
    if flagged:
        log.warning("masks: %d of %d masks look wrong (see %s): %s", len(flagged), len(records),
                    scan.masks_report.name, ", ".join(flagged[:8]))
    return {"masks": len(records), "flagged": len(flagged), "backend": cfg.backend}
