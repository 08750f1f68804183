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
255 = object, 0 = ignore. :func:`export_masks_colmap` and :func:`export_masks_openmvs`
expose the same files under COLMAP's and OpenMVS's names.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import MasksConfig, PipelineConfig
from limbscan.errors import InputError, StageError
from limbscan.fileio import read_json, write_image, write_json
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.logs import progress
from limbscan.markerfiles import MarkerPose, load_marker_corners, load_marker_poses
from limbscan.scanfolder import ScanFolder
from limbscan.segmentation import (
    OnnxSegmenter,
    aruco_detector,
    describe_model,
    detect_markers,
    hull_consistent,
    map_prior,
    marker_prior,
    model_path,
    segment_frame,
)

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- adapters


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _export(src_dir: Path, dst_dir: Path, name: str) -> list[Path]:
    src_dir, dst_dir = Path(src_dir), Path(dst_dir)
    masks = sorted(src_dir.glob("*.png"))
    if not masks:
        raise InputError(f"no masks in {src_dir}", "run the masks stage first")
    dst_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for m in masks:
        target = dst_dir / name.format(name=m.name, stem=m.stem)
        _link_or_copy(m, target)
        out.append(target)
    return out


def export_masks_colmap(src_dir: Path, dst_dir: Path) -> list[Path]:
    """Expose masks under COLMAP's names: ``<image name>.png`` (e.g. ``frame_000123.png.png``).

    Hard links (copies where links are impossible) into ``dst_dir``; black = ignored."""
    return _export(src_dir, dst_dir, "{name}.png")


def export_masks_openmvs(src_dir: Path, dst_dir: Path) -> list[Path]:
    """Expose masks under OpenMVS's names: ``<image stem>.mask.png`` (label 0 = ignored)."""
    return _export(src_dir, dst_dir, "{stem}.mask.png")


# --------------------------------------------------------------------------- stage


def _frames_camera(scan: ScanFolder, scan_input: ScanInput, size: tuple[int, int]
                   ) -> CameraIntrinsics:
    path = scan.frames_camera
    if path.is_file():
        data = read_json(path)
        cam = CameraIntrinsics(**{k: v for k, v in data.items()
                                  if k in CameraIntrinsics.__dataclass_fields__})
    else:
        cam = scan_input.camera
    if (cam.width, cam.height) != size:
        cam = cam.scaled(*size)
    return cam


def flag_outliers(fractions: Sequence[float], ratio: float, half: int = 3) -> list[bool]:
    """Frames whose foreground fraction is far from the median of their neighbours."""
    f = np.asarray(fractions, float)
    out = []
    for i in range(len(f)):
        nb = np.concatenate([f[max(0, i - half):i], f[i + 1:i + 1 + half]])
        if len(nb) == 0:
            out.append(False)
            continue
        med = float(np.median(nb))
        out.append(bool(med > 0 and abs(f[i] - med) > ratio * med))
    return out


def contact_sheet(path: Path, frames: Sequence[Path], masks: Sequence[np.ndarray],
                  labels: Sequence[str], cols: int = 6, tile_w: int = 240) -> None:
    """A grid of frames with their masks overlaid (object tinted, ignored area darkened)."""
    n = len(frames)
    if n == 0:
        return
    pick = np.unique(np.linspace(0, n - 1, min(n, 24)).round().astype(int))
    tiles = []
    for i in pick:
        img = cv2.imread(str(frames[i]), cv2.IMREAD_COLOR)
        if img is None:
            continue
        h, w = img.shape[:2]
        th = round(tile_w * h / w)
        img = cv2.resize(img, (tile_w, th), interpolation=cv2.INTER_AREA)
        m = cv2.resize(masks[i], (tile_w, th), interpolation=cv2.INTER_NEAREST) > 0
        over = img.astype(np.float32)
        over[~m] *= 0.35
        over[m] = 0.7 * over[m] + 0.3 * np.array([60, 200, 60], np.float32)
        tile = over.astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(tile, contours, -1, (0, 255, 255), 1)
        cv2.putText(tile, labels[i], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    if not tiles:
        return
    th = max(t.shape[0] for t in tiles)
    rows = []
    for r in range(0, len(tiles), cols):
        row = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0))) for t in tiles[r:r + cols]]
        row += [np.zeros((th, tile_w, 3), np.uint8)] * (cols - len(row))
        rows.append(np.hstack(row))
    write_image(path, np.vstack(rows))


def _marker_map(scan: ScanFolder, config: PipelineConfig
                ) -> tuple[dict[str, MarkerPose], list[np.ndarray], float]:
    """Stage C's frame poses and marker corners for ``masks.prior: map`` (empty when the
    prior is per frame, or when stage C has not run: every frame then uses its own
    markers)."""
    cfg = config.masks
    if not cfg.use_markers or cfg.prior != "map":
        return {}, [], 0.0
    if not (scan.marker_map.is_file() and scan.marker_cameras.is_file()):
        log.info("masks: no marker map (%s): priors from each frame's markers",
                 scan.marker_map)
        return {}, [], 0.0
    size_mm, corners = load_marker_corners(scan.marker_map)
    return load_marker_poses(scan.marker_cameras), list(corners.values()), size_mm


def _cut_to_hull(masks: list[np.ndarray], records: list[dict[str, Any]],
                 poses: dict[str, MarkerPose], corners: list[np.ndarray],
                 cam: CameraIntrinsics | None, cfg: MasksConfig) -> dict[str, Any]:
    """Cut the masks of the frames stage C posed to their common visual hull (in place);
    a summary for the report."""
    idx = [i for i, r in enumerate(records) if r["prior"] == "map"]
    if cfg.hull_votes <= 0 or cam is None or len(idx) <= cfg.hull_votes:
        return {"frames": 0}
    C = np.concatenate(corners)
    r_max = float(np.max(np.hypot(C[:, 0], C[:, 1])))
    cut = hull_consistent([masks[i] for i in idx],
                          [(poses[records[i]["frame"]].R, poses[records[i]["frame"]].t)
                           for i in idx], cam.K, cam.dist, r_max,
                          (1.0 + cfg.footprint_margin) * r_max,
                          (-(cfg.base_thickness_mm + 10.0), 10.0, cfg.max_height_mm),
                          cfg.hull_voxel_mm, cfg.hull_votes, cfg.hull_min_fraction)
    removed = []
    for i, m in zip(idx, cut, strict=True):
        before = max(int(np.count_nonzero(masks[i])), 1)
        removed.append(1.0 - int(np.count_nonzero(m)) / before)
        records[i]["hull_removed_fraction"] = round(removed[-1], 5)
        masks[i] = m
    return {"frames": len(idx), "voxel_mm": cfg.hull_voxel_mm, "votes": cfg.hull_votes,
            "min_fraction": cfg.hull_min_fraction,
            "removed_fraction_mean": round(float(np.mean(removed)), 5),
            "removed_fraction_max": round(float(np.max(removed)), 5)}


def load_segmenter(config: PipelineConfig) -> OnnxSegmenter | None:
    """The configured ONNX model (None for the GrabCut backend); fails before any work."""
    cfg = config.masks
    if cfg.backend != "onnx":
        return None
    return OnnxSegmenter(model_path(cfg.model), cfg.input_size, config.runtime.n_threads())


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
        prior, source = None, "none"
        pose = poses.get(frame.name)
        if pose is not None:
            prior = map_prior(map_corners, pose.R, pose.t, cam.K, cam.dist, size_mm,
                              cfg.max_height_mm, cfg.footprint_margin, cfg.base_thickness_mm)
            source = "map" if prior is not None else "none"
        if prior is None and detector is not None:
            corners, _ = detect_markers(detector, image)
            prior = marker_prior(corners, cam.K, cam.dist, scan_input.info.markers.size_mm,
                                 cfg.max_height_mm, cfg.footprint_margin, cfg.base_thickness_mm)
            source = "frame" if prior is not None else "none"
        result = segment_frame(image, cfg, prior, model)
        masks.append(result.mask)
        records.append({"frame": frame.name, "prior": source, "markers": result.markers,
                        "flags": list(result.flags)})
    hull = _cut_to_hull(masks, records, poses, map_corners, cam, cfg)
    for frame, mask, r in zip(frames, masks, records, strict=True):
        write_image(scan.mask_path(frame), mask)
        r["foreground_fraction"] = round(float(np.count_nonzero(mask)) / mask.size, 5)
        if not np.any(mask) and "empty" not in r["flags"]:
            r["flags"].append("empty")
    outliers = flag_outliers([r["foreground_fraction"] for r in records], cfg.outlier_ratio)
    for r, o in zip(records, outliers, strict=True):
        if o:
            r["flags"].append("far_from_neighbours")
    flagged = [r["frame"] for r in records if r["flags"] and r["flags"] != ["touches_border"]]
    empty = [r["frame"] for r in records if "empty" in r["flags"]]
    write_json(scan.masks_report, {
        "backend": cfg.backend, "refine": cfg.refine, **describe_model(model),
        "prior": cfg.prior if cfg.use_markers else "none",
        "frames_with_map_prior": sum(r["prior"] == "map" for r in records),
        "hull": hull,
        "frames": len(records), "flagged": flagged, "empty": empty,
        "mean_foreground_fraction": float(np.mean([r["foreground_fraction"] for r in records])),
        "per_frame": records,
    })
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
