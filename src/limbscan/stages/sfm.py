"""Stage D `sfm`: pycolmap structure-from-motion, metrically aligned to the marker frame.

Reads the frames (01_frames), their masks (02_masks) and the marker-map camera
poses (03_markers); writes to 04_sfm/ the undistorted PINHOLE images and masks
COLMAP used, the database, the aligned model (``model/`` binary, ``model_txt/``,
``points.ply``; marker frame, mm), ``cameras.png`` and ``report.json``.

Mapping strategies, tried in turn until one registers enough frames and aligns
within ``sfm.max_alignment_residual_mm``: COLMAP's incremental mapper; the same
from the best initial pair (most verified inliers at a good viewing angle); the
marker-map poses as starting poses (triangulation, then bundle adjustment of
poses and points); ``sfm.mapper: marker-poses`` tries the last one first. The
aligned model is then refined by ``sfm.refine``: by default one bundle adjustment
of all poses and points together with the marker corners each frame saw
(03_markers/observations.json, the map's corners held).
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from limbscan import colmap_sfm as cs
from limbscan import keypoint_refinement as kr
from limbscan.config import PipelineConfig, SfmConfig, to_dict
from limbscan.errors import ConfigError, InputError, StageError
from limbscan.fileio import write_json
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.markerfiles import (
    MarkerPose,
    load_marker_corners,
    load_marker_observations,
    load_marker_poses,
)
from limbscan.scanfolder import ScanFolder
from limbscan.stages.masks import export_masks_colmap

log = logging.getLogger(__name__)

STAGE = "sfm"


def _frame_camera(scan: ScanFolder, scan_input: ScanInput, first_frame: Path) -> CameraIntrinsics:
    img = cv2.imread(str(first_frame), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read frame {first_frame}", "re-run the frames stage (--from frames)")
    h, w = img.shape[:2]
    if scan.frames_camera.is_file():
        cam = cs.load_intrinsics(scan.frames_camera)
        source = str(scan.frames_camera)
    else:
        cam = scan_input.camera.scaled(w, h)
        source = str(scan_input.camera_yaml)
    if (cam.width, cam.height) != (w, h):
        raise StageError(STAGE, f"intrinsics in {source} are for {cam.width}x{cam.height} but the "
                         f"frames are {w}x{h}", "re-run the frames stage (--from frames)")
    return cam


def _check_init_pair(cfg: SfmConfig, names: list[str]) -> None:
    if not cfg.init_pair:
        return
    if len(cfg.init_pair) != 2:
        raise ConfigError(f"'sfm.init_pair' needs two frame names, got {list(cfg.init_pair)}")
    missing = [n for n in cfg.init_pair if n not in names]
    if missing:
        raise ConfigError(f"'sfm.init_pair': no frame named {', '.join(missing)}",
                          "use two file names from 01_frames/images/")


def _init_pair_ids(cfg: SfmConfig, ids: dict[str, int]) -> tuple[int, int] | None:
    if not cfg.init_pair or any(n not in ids for n in cfg.init_pair):
        return None
    return ids[cfg.init_pair[0]], ids[cfg.init_pair[1]]


def reconstruct_sparse(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput
                       ) -> dict[str, Any]:
    cfg = config.sfm
    threads = config.runtime.n_threads()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    frames = scan.frame_paths()
    if len(frames) < 3:
        raise StageError(STAGE, f"only {len(frames)} frames in {scan.frames_dir}",
                         "re-run the frames stage (--from frames) with more frames")
    masks = [scan.mask_path(f) for f in frames]
    missing = [m for m in masks if not m.is_file()]
    if missing:
        raise StageError(STAGE, f"{len(missing)} frames have no mask (e.g. {missing[0]})",
                         "re-run the masks stage (--from masks)")
    if not scan.marker_cameras.is_file():
        raise StageError(STAGE, f"no marker-map cameras ({scan.marker_cameras})",
                         "re-run the markers stage (--from markers)")
    poses = load_marker_poses(scan.marker_cameras)
    names = [f.name for f in frames]
    posed = [n for n in names if n in poses]
    if len(posed) < 3:
        raise StageError(STAGE, f"only {len(posed)} frames have a marker-map pose in "
                         f"{scan.marker_cameras}; at least 3 are needed for the metric alignment",
                         "film the marker base in more frames (markers visible, in focus)")
    camera = _frame_camera(scan, scan_input, frames[0])
    _check_init_pair(cfg, names)

    out = scan.stage_dir(STAGE)
    colmap_log = scan.tool_log(STAGE, "colmap")
    database = scan.sfm_database
    if database.exists():
        database.unlink()
    with cs.colmap_log(colmap_log):
        pinhole = cs.prepare_images(frames, masks, camera, scan.sfm_images_dir, scan.sfm_masks_dir)
        timings["prepare_s"] = time.perf_counter() - t0

        t = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=out, prefix=".sift_input") as tmp:
            masks_colmap, images = Path(tmp) / "masks", scan.sfm_images_dir
            export_masks_colmap(scan.sfm_masks_dir, masks_colmap)
            if cfg.blank_background_px >= 0 or cfg.sift_clahe > 0:
                images = Path(tmp) / "images"
                cs.sift_images(scan.sfm_images_dir, scan.sfm_masks_dir, names, images,
                               cfg.blank_background_px, cfg.sift_clahe, threads)
            cs.extract_features(database, images, names, masks_colmap, pinhole,
                                cfg.max_image_size, cfg.max_num_features, threads,
                                cfg.sift_peak_threshold, cfg.sift_first_octave)
        timings["extract_s"] = time.perf_counter() - t

        t = time.perf_counter()
        n_pairs = cs.match_features(database, cfg.matcher, names, poses, cfg.pose_neighbours,
                                    threads, scan.sfm_pairs, cfg.max_pair_angle_deg)
        pose_check: dict[str, int] = {}
        if cfg.pose_check_px > 0:
            pose_check = cs.filter_matches_by_poses(database, poses, cfg.pose_check_px)
            log.info("sfm: %d of %d verified pairs contradict the marker-map poses and were "
                     "dropped (%d of %d matches)", pose_check["pairs_removed"],
                     pose_check["pairs_checked"], pose_check["matches_removed"],
                     pose_check["matches_checked"])
        timings["match_s"] = time.perf_counter() - t
        ids = cs.database_images(database)

        (rec, alignment, chosen), attempts = _map_and_align(
            scan, cfg, threads, database, poses, ids, len(names), timings)

    keypoints: dict[str, Any] = {}
    if cfg.refine_keypoints:
        t = time.perf_counter()
        keypoints = _refine_keypoints(scan, cfg, rec, threads)
        timings["keypoints_s"] = time.perf_counter() - t
    anchor: dict[str, Any] = {"frames_fixed": 0}
    joint: dict[str, Any] = {}
    if cfg.refine == "markers":
        t = time.perf_counter()
        joint = _adjust_with_markers(scan, cfg, rec, poses, threads)
        timings["adjust_s"] = time.perf_counter() - t
    elif cfg.refine == "anchor":
        t = time.perf_counter()
        disagreement = cs.centre_residuals(rec, poses)
        trusted = {n for n, p in poses.items()
                   if p.n_tags >= cfg.anchor_min_tags and p.rms_px <= cfg.anchor_max_rms_px}
        reliable = {n for n in trusted
                    if disagreement.get(n, float("inf")) <= cfg.anchor_max_disagreement_mm}
        anchor = cs.anchor_to_marker_poses(rec, poses, reliable, threads)
        # a frame left free whose features, triangulated from the held frames, reproject as
        # well at its marker pose: both poses explain its few, grazing features, and the
        # marker map is the better held
        explained = {n for n in trusted - reliable if n in disagreement
                     and (e := cs.reprojection_at_pose(rec, n, poses[n])) is not None
                     and e <= cfg.anchor_max_reprojection_px}
        if explained:
            anchor = cs.anchor_to_marker_poses(rec, poses, reliable | explained, threads)
        anchor["frames_explained_by_marker_pose"] = sorted(explained)
        cs.drop_weak_images(rec)
        timings["anchor_s"] = time.perf_counter() - t
        log.info("sfm: %d frames held at their marker-map poses, %d refined by features; "
                 "camera centres now within %.3f mm (median) / %.3f mm (max) of the marker map",
                 anchor["frames_fixed"], anchor["frames_free"], anchor["centre_residual_median_mm"],
                 anchor["centre_residual_max_mm"])

    registered = rec.num_reg_images()
    t = time.perf_counter()
    cs.write_model(rec, scan.sfm_model_dir, scan.sfm_model_txt_dir, scan.sfm_points)
    cs.plot_model(rec, scan.sfm_plot)
    timings["write_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0

    reg_names = {img.name for img in rec.images.values() if img.has_pose}
    report: dict[str, Any] = {
        "frames": len(names),
        "registered": registered,
        "registered_fraction": round(registered / len(names), 4),
        "unregistered": sorted(set(names) - reg_names),
        "frames_with_marker_pose": len(posed),
        "strategy": chosen["strategy"],
        "misregistered": chosen["misregistered"],
        "attempts": attempts,
        "matcher": cfg.matcher,
        "pairs": n_pairs,
        "verified_pairs": _num_verified_pairs(database),
        "pose_check": pose_check,
        **cs.model_stats(rec),
        "alignment": alignment.summary(),
        "anchor": anchor,
        "marker_adjustment": joint,
        "keypoint_refinement": keypoints,
        "camera": {"model": "PINHOLE", "width": pinhole.width, "height": pinhole.height,
                   "opencv": {"fx": pinhole.fx, "fy": pinhole.fy, "cx": pinhole.cx,
                              "cy": pinhole.cy},
                   "colmap_params": cs.colmap_params(pinhole),
                   "undistorted": camera.has_distortion},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "config": to_dict(cfg),
        "colmap_log": str(colmap_log),
        "pycolmap": pycolmap.__version__,
    }
    write_json(scan.sfm_report, report)
    log.info("sfm: registered %d/%d frames with %s (%s), %d points, reprojection %.2f px, "
             "alignment residual median %.3f mm max %.3f mm, scale %.5f",
             registered, len(names), report["strategy"], cfg.matcher, rec.num_points3D(),
             report["mean_reprojection_error_px"], alignment.median_mm, alignment.max_mm,
             alignment.scale)
    return {k: report[k] for k in ("frames", "registered", "registered_fraction", "strategy",
                                   "matcher", "points", "mean_reprojection_error_px")} | {
        "alignment_residual_median_mm": report["alignment"]["residual_median_mm"],
        "alignment_residual_max_mm": report["alignment"]["residual_max_mm"],
        "scale": alignment.scale,
    }


def _refine_keypoints(scan: ScanFolder, cfg: SfmConfig, rec: pycolmap.Reconstruction,
                      threads: int) -> dict[str, Any]:
    """Every track's keypoints re-measured by patch alignment, then the points
    re-triangulated with the poses held (:mod:`limbscan.keypoint_refinement`)."""
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()
    report = kr.refine_keypoints(rec, scan.sfm_images_dir,
                                 kr.RefineParams(half_mm=cfg.keypoint_patch_half_mm), threads)
    report["retriangulated"] = bool(report["refined"]) and cs.adjust_points(rec, threads)
    rec.update_point_3d_errors()
    report["reprojection_px"] = {"before": round(float(before), 4),
                                 "after": round(float(rec.compute_mean_reprojection_error()), 4)}
    log.info("sfm: refined %d of %d track observations (median shift %s px); "
             "reprojection %.3f -> %.3f px", report["refined"], report["observations"],
             report["median_shift_px"], report["reprojection_px"]["before"],
             report["reprojection_px"]["after"])
    return report


def _adjust_with_markers(scan: ScanFolder, cfg: SfmConfig, rec: pycolmap.Reconstruction,
                         poses: dict[str, MarkerPose], threads: int) -> dict[str, Any]:
    """Bundle adjustment of the features together with stage C's marker corners."""
    if not scan.marker_observations.is_file():
        raise StageError(STAGE, f"no marker observations ({scan.marker_observations})",
                         "re-run the markers stage (--from markers)")
    observations = load_marker_observations(scan.marker_observations)
    _, corners = load_marker_corners(scan.marker_map)
    before = cs.marker_residuals(rec, observations, corners)
    joint = cs.adjust_with_markers(rec, observations, corners, threads, rounds=cfg.corner_rounds,
                                   max_weight=cfg.corner_max_weight)
    cs.drop_weak_images(rec)
    residuals = list(cs.centre_residuals(rec, poses).values()) or [0.0]
    joint.update(corner_rms_before_px=(round(float(np.sqrt(np.mean(before ** 2))), 4)
                                       if len(before) else None),
                 centre_to_marker_pose_median_mm=round(float(np.median(residuals)), 4),
                 centre_to_marker_pose_max_mm=round(float(np.max(residuals)), 4))
    if not joint["corner_points"]:
        log.warning("sfm: no marker corner is seen by two registered frames; the model is "
                    "left as aligned")
    else:
        log.info("sfm: adjusted with %d marker corners (weight %d): corner RMS %.3f px, "
                 "feature RMS %.3f px; camera centres within %.3f mm (median) of the "
                 "marker-map poses", joint["corner_points"], joint["history"][-1]["weight"],
                 joint["corner_rms_px"], joint["feature_rms_px"],
                 joint["centre_to_marker_pose_median_mm"])
    return joint


def _num_verified_pairs(database: Path) -> int:
    db = pycolmap.Database.open(database)
    try:
        return int(db.num_verified_image_pairs())
    finally:
        db.close()


Tried = tuple[pycolmap.Reconstruction, cs.Alignment, dict[str, Any]]


def _map_and_align(
    scan: ScanFolder,
    cfg: SfmConfig,
    threads: int,
    database: Path,
    poses: dict[str, MarkerPose],
    ids: dict[str, int],
    n_frames: int,
    timings: dict[str, float],
) -> tuple[Tried, list[dict[str, Any]]]:
    """Run the mapping strategies in turn; return the chosen aligned model.

    An attempt is good when it registers ``min_registered_fraction`` of the frames and
    its median camera-centre residual to the marker map is within
    ``max_alignment_residual_mm``. Frames whose own residual exceeds
    ``max_camera_residual_mm`` are misregistrations (e.g. a view matched to the
    wrong, identical-looking marker of the ring): they are deregistered, and the
    marker-pose strategy, which such ambiguities cannot fool, is tried as well; the
    good attempt registering most frames wins (the earlier one on a tie)."""
    out = scan.stage_dir(STAGE)
    attempts: list[dict[str, Any]] = []
    good: list[Tried] = []
    tried: list[Tried] = []
    forced = _init_pair_ids(cfg, ids)
    names_by_id = {v: k for k, v in ids.items()}

    def attempt(strategy: str, build: Any) -> tuple[bool, bool]:
        """(good, clean): clean = good with no misregistered frame."""
        t = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=out, prefix=".mapping") as tmp:
            try:
                rec = build(Path(tmp))
            except RuntimeError as exc:  # pycolmap raises RuntimeError on internal failures
                log.warning("sfm: %s failed: %s", strategy, exc)
                rec = None
        entry: dict[str, Any] = {"strategy": strategy, "registered": 0,
                                 "registered_fraction": 0.0, "residual_median_mm": None,
                                 "misregistered": []}
        ok = clean = False
        if rec is not None:
            entry["registered_before_check"] = rec.num_reg_images()
            alignment = cs.align_to_markers(rec, poses, cfg.max_alignment_residual_mm)
            outliers = sorted(n for n, r in alignment.residuals_mm.items()
                              if r > cfg.max_camera_residual_mm)
            if outliers and alignment.median_mm <= cfg.max_alignment_residual_mm:
                log.warning("sfm: %s: %d frames lie more than %g mm from their marker-map "
                            "pose and are dropped as misregistered (%s)", strategy,
                            len(outliers), cfg.max_camera_residual_mm,
                            ", ".join(outliers[:5]) + (" ..." if len(outliers) > 5 else ""))
                cs.deregister_images(rec, outliers)
                alignment = cs.align_to_markers(rec, poses, cfg.max_alignment_residual_mm)
                entry["misregistered"] = outliers
            reg = rec.num_reg_images()
            entry.update(registered=reg, registered_fraction=round(reg / n_frames, 4),
                         residual_median_mm=(round(alignment.median_mm, 4)
                                             if alignment.residuals_mm else None),
                         residual_max_mm=(round(alignment.max_mm, 4)
                                          if alignment.residuals_mm else None))
            ok = (reg / n_frames >= cfg.min_registered_fraction
                  and alignment.median_mm <= cfg.max_alignment_residual_mm)
            clean = ok and not entry["misregistered"]
            tried.append((rec, alignment, entry))
            if ok:
                good.append((rec, alignment, entry))
        entry["seconds"] = round(time.perf_counter() - t, 3)
        entry["ok"] = ok
        attempts.append(entry)
        timings[f"map_{strategy}_s"] = entry["seconds"]
        log.info("sfm: %s registered %d/%d frames%s", strategy, entry["registered"], n_frames,
                 "" if entry["residual_median_mm"] is None
                 else f", alignment residual median {entry['residual_median_mm']:.3f} mm")
        return ok, clean

    def best() -> tuple[Tried, list[dict[str, Any]]]:
        chosen = max(good, key=lambda g: g[0].num_reg_images())  # first of the ties
        chosen[2]["chosen"] = True
        return chosen, attempts

    def from_poses(refine: bool) -> Any:
        return lambda d: cs.map_from_poses(database, scan.sfm_images_dir, d, poses, threads,
                                           cfg.seed, refine)

    poses_first = cfg.mapper == "marker-poses" and forced is None
    if poses_first:
        # The marker-corner adjustment that follows refines poses and points together.
        ok, clean = attempt("marker-poses", from_poses(refine=cfg.refine != "markers"))
        if clean:
            return best()
    first = "incremental" if forced is None else "incremental-forced-pair"
    if forced is not None:
        log.info("sfm: first attempt starts from %s", " + ".join(cfg.init_pair))
    ok, clean = attempt(first, lambda d: cs.map_incremental(
        database, scan.sfm_images_dir, d, threads, cfg.seed, forced))
    if clean:
        return best()
    if not ok:
        pair = cs.best_initial_pair(database, poses, exclude=[forced] if forced else [])
        if pair is not None:
            log.info("sfm: retrying from the best initial pair %s + %s",
                     names_by_id.get(pair[0]), names_by_id.get(pair[1]))
            ok, clean = attempt("incremental-best-pair", lambda d: cs.map_incremental(
                database, scan.sfm_images_dir, d, threads, cfg.seed, pair))
            if clean:
                return best()
    if not poses_first:
        log.info("sfm: %s from the marker-map poses",
                 "cross-checking" if good else "retrying")
        attempt("marker-poses", from_poses(refine=True))
    if good:
        return best()
    raise _failure(cfg, tried, attempts, n_frames)


def _failure(cfg: SfmConfig, tried: list[Tried], attempts: list[dict[str, Any]],
             n_frames: int) -> StageError:
    strategies = ", ".join(a["strategy"] for a in attempts)
    enough = [t for t in tried
              if t[2]["registered_before_check"] / n_frames >= cfg.min_registered_fraction
              and not t[2]["misregistered"]]
    if enough:
        _, alignment, entry = min(enough, key=lambda t: t[1].median_mm)
        if not alignment.residuals_mm:
            return StageError(STAGE, "the model could not be aligned to the marker frame "
                              f"(fewer than 3 registered frames have a marker pose; tried "
                              f"{strategies})", "check 03_markers/cameras.json")
        return StageError(
            STAGE,
            f"alignment to the marker frame failed: median camera-centre residual "
            f"{alignment.median_mm:.2f} mm (max {alignment.max_mm:.2f} mm) exceeds "
            f"sfm.max_alignment_residual_mm = {cfg.max_alignment_residual_mm:g} mm "
            f"({entry['strategy']}, tried {strategies})",
            "the marker-map poses (03_markers/cameras.json) disagree with the images: check the "
            "marker map (03_markers/map.png) and that all frames come from one scan")
    best = max((a["registered"] for a in attempts), default=0)
    return StageError(
        STAGE,
        f"registered only {best}/{n_frames} frames ({best / n_frames:.0%}), below "
        f"sfm.min_registered_fraction = {cfg.min_registered_fraction:.0%} (tried {strategies})",
        "check that the masks cover the limb and base (02_masks/contact_sheet.jpg), film with "
        "more overlap between frames, or set sfm.matcher: exhaustive")

