"""The orchestration of stage D (``limbscan.stages.sfm``): features, the mapping
strategies in turn, the refinements of the aligned model and ``report.json``.

Mapping strategies, tried in turn until one registers enough frames and aligns
within ``sfm.max_alignment_residual_mm``: COLMAP's incremental mapper; the same
from the best initial pair (most verified inliers at a good viewing angle); the
marker-map poses as starting poses (triangulation, then bundle adjustment of
poses and points); ``sfm.mapper: marker-poses`` tries the last one first. The
aligned model is then refined by ``sfm.refine``: by default one bundle adjustment
of all poses and points together with the marker corners each frame saw (stage C's
observations, the map's corners held).

The functions take plain paths, arrays and the :class:`~limbscan.config.SfmConfig`;
the stage adapter reads and writes the scan folder.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from limbscan.config import SfmConfig, to_dict
from limbscan.errors import StageError
from limbscan.inputs import CameraIntrinsics
from limbscan.records import MarkerPose
from limbscan.sfm import keypoints as kr
from limbscan.sfm.adjust import (
    adjust_points,
    adjust_with_markers,
    anchor_to_marker_poses,
    deregister_images,
    drop_weak_images,
    marker_residuals,
    reprojection_at_pose,
)
from limbscan.sfm.align import Alignment, align_to_markers, centre_residuals
from limbscan.sfm.camera import colmap_params
from limbscan.sfm.features import extract_features
from limbscan.sfm.images import sift_images
from limbscan.sfm.mapping import best_initial_pair, database_images, map_from_poses, map_incremental
from limbscan.sfm.matching import filter_matches_by_poses, match_features
from limbscan.sfm.model import model_stats

log = logging.getLogger(__name__)

STAGE = "sfm"

Tried = tuple[pycolmap.Reconstruction, Alignment, dict[str, Any]]


@dataclass
class SparseModel:
    """The aligned model :func:`map_sparse` chose, how it was found, and the reports of
    its refinements (:func:`refine_keypoints`, :func:`refine_with_markers`)."""

    rec: pycolmap.Reconstruction
    alignment: Alignment
    chosen: dict[str, Any]
    attempts: list[dict[str, Any]]
    pairs: int
    pose_check: dict[str, int]
    keypoints: dict[str, Any] = field(default_factory=dict)
    anchor: dict[str, Any] = field(default_factory=lambda: {"frames_fixed": 0})
    marker_adjustment: dict[str, Any] = field(default_factory=dict)


def detect_features(database: Path, images_dir: Path, masks_dir: Path, names: Sequence[str],
                    masks_colmap: Path, sift_dir: Path, pinhole: CameraIntrinsics,
                    cfg: SfmConfig, threads: int) -> None:
    """SIFT on the images COLMAP uses (``images_dir``, their masks ``masks_dir``; the masks
    under COLMAP's names in ``masks_colmap``) into a new ``database``: through the copies
    :func:`~limbscan.sfm.images.sift_images` writes to ``sift_dir`` when
    ``sfm.blank_background_px >= 0`` or ``sfm.sift_clahe > 0``."""
    images = images_dir
    if cfg.blank_background_px >= 0 or cfg.sift_clahe > 0:
        images = sift_dir
        sift_images(images_dir, masks_dir, names, images,
                    cfg.blank_background_px, cfg.sift_clahe, threads)
    extract_features(database, images, names, masks_colmap, pinhole,
                     cfg.max_image_size, cfg.max_num_features, threads,
                     cfg.sift_peak_threshold, cfg.sift_first_octave)


def map_sparse(database: Path, images_dir: Path, work_dir: Path, pairs_file: Path,
               names: list[str], poses: dict[str, MarkerPose], cfg: SfmConfig, threads: int,
               timings: dict[str, float]) -> SparseModel:
    """Match the features of ``database`` (the pose-based pairs written to ``pairs_file``),
    drop the matches that contradict the marker-map poses (``sfm.pose_check_px``), then
    :func:`map_and_align`."""
    t = time.perf_counter()
    n_pairs = match_features(database, cfg.matcher, names, poses, cfg.pose_neighbours,
                             threads, pairs_file, cfg.max_pair_angle_deg)
    pose_check: dict[str, int] = {}
    if cfg.pose_check_px > 0:
        pose_check = filter_matches_by_poses(database, poses, cfg.pose_check_px)
        log.info("sfm: %d of %d verified pairs contradict the marker-map poses and were "
                 "dropped (%d of %d matches)", pose_check["pairs_removed"],
                 pose_check["pairs_checked"], pose_check["matches_removed"],
                 pose_check["matches_checked"])
    timings["match_s"] = time.perf_counter() - t
    ids = database_images(database)

    (rec, alignment, chosen), attempts = map_and_align(
        cfg, threads, database, images_dir, work_dir, poses, ids, len(names), timings)
    return SparseModel(rec, alignment, chosen, attempts, n_pairs, pose_check)


def refine_keypoints(model: SparseModel, images_dir: Path, cfg: SfmConfig, threads: int,
                     timings: dict[str, float]) -> None:
    """``sfm.refine_keypoints``: :func:`_refine_keypoints` (the images of ``images_dir``)
    into ``model.keypoints``."""
    if cfg.refine_keypoints:
        t = time.perf_counter()
        model.keypoints = _refine_keypoints(images_dir, cfg, model.rec, threads)
        timings["keypoints_s"] = time.perf_counter() - t


def refine_with_markers(model: SparseModel, poses: dict[str, MarkerPose],
                        observations: dict[str, dict[int, np.ndarray]],
                        corners: dict[int, np.ndarray], cfg: SfmConfig, threads: int,
                        timings: dict[str, float]) -> None:
    """``sfm.refine``: ``markers``, the bundle adjustment with the marker corners
    (``observations`` and ``corners`` as :func:`_adjust_with_markers` takes them;
    unused otherwise), into ``model.marker_adjustment``; ``anchor``, frames held at their
    marker-map poses, into ``model.anchor``; ``features``: nothing more."""
    rec = model.rec
    if cfg.refine == "markers":
        t = time.perf_counter()
        model.marker_adjustment = _adjust_with_markers(observations, corners, cfg, rec, poses,
                                                       threads)
        timings["adjust_s"] = time.perf_counter() - t
    elif cfg.refine == "anchor":
        t = time.perf_counter()
        disagreement = centre_residuals(rec, poses)
        trusted = {n for n, p in poses.items()
                   if p.n_tags >= cfg.anchor_min_tags and p.rms_px <= cfg.anchor_max_rms_px}
        reliable = {n for n in trusted
                    if disagreement.get(n, float("inf")) <= cfg.anchor_max_disagreement_mm}
        anchor = anchor_to_marker_poses(rec, poses, reliable, threads)
        # a frame left free whose features, triangulated from the held frames, reproject as
        # well at its marker pose: both poses explain its few, grazing features, and the
        # marker map is the better held
        explained = {n for n in trusted - reliable if n in disagreement
                     and (e := reprojection_at_pose(rec, n, poses[n])) is not None
                     and e <= cfg.anchor_max_reprojection_px}
        if explained:
            anchor = anchor_to_marker_poses(rec, poses, reliable | explained, threads)
        anchor["frames_explained_by_marker_pose"] = sorted(explained)
        drop_weak_images(rec)
        model.anchor = anchor
        timings["anchor_s"] = time.perf_counter() - t
        log.info("sfm: %d frames held at their marker-map poses, %d refined by features; "
                 "camera centres now within %.3f mm (median) / %.3f mm (max) of the marker map",
                 anchor["frames_fixed"], anchor["frames_free"], anchor["centre_residual_median_mm"],
                 anchor["centre_residual_max_mm"])


def _refine_keypoints(images_dir: Path, cfg: SfmConfig, rec: pycolmap.Reconstruction,
                      threads: int) -> dict[str, Any]:
    """Every track's keypoints re-measured by patch alignment, then the points
    re-triangulated with the poses held (:mod:`limbscan.sfm.keypoints`)."""
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()
    report = kr.refine_keypoints(rec, images_dir,
                                 kr.RefineParams(half_mm=cfg.keypoint_patch_half_mm), threads)
    report["retriangulated"] = bool(report["refined"]) and adjust_points(rec, threads)
    rec.update_point_3d_errors()
    report["reprojection_px"] = {"before": round(float(before), 4),
                                 "after": round(float(rec.compute_mean_reprojection_error()), 4)}
    log.info("sfm: refined %d of %d track observations (median shift %s px); "
             "reprojection %.3f -> %.3f px", report["refined"], report["observations"],
             report["median_shift_px"], report["reprojection_px"]["before"],
             report["reprojection_px"]["after"])
    return report


def _adjust_with_markers(observations: dict[str, dict[int, np.ndarray]],
                         corners: dict[int, np.ndarray], cfg: SfmConfig,
                         rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose],
                         threads: int) -> dict[str, Any]:
    """Bundle adjustment of the features together with stage C's marker corners
    (``observations``: image name -> tag -> 4 x 2 corners in OpenCV pixels;
    ``corners``: tag -> 4 x 3 map corners, mm)."""
    before = marker_residuals(rec, observations, corners)
    joint = adjust_with_markers(rec, observations, corners, threads, rounds=cfg.corner_rounds,
                                max_weight=cfg.corner_max_weight)
    drop_weak_images(rec)
    residuals = list(centre_residuals(rec, poses).values()) or [0.0]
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


def sparse_report(model: SparseModel, names: list[str], poses: dict[str, MarkerPose],
                  camera: CameraIntrinsics, pinhole: CameraIntrinsics, database: Path,
                  cfg: SfmConfig, timings: dict[str, float], colmap_log: Path) -> dict[str, Any]:
    """The stage's ``report.json``: frames registered, the mapping attempts, the model's
    statistics, its alignment and refinements, the camera COLMAP used (``pinhole``, from
    the frames' ``camera``), ``timings`` (seconds) and the configuration."""
    rec, alignment, chosen = model.rec, model.alignment, model.chosen
    registered = rec.num_reg_images()
    posed = [n for n in names if n in poses]
    reg_names = {img.name for img in rec.images.values() if img.has_pose}
    report: dict[str, Any] = {
        "frames": len(names),
        "registered": registered,
        "registered_fraction": round(registered / len(names), 4),
        "unregistered": sorted(set(names) - reg_names),
        "frames_with_marker_pose": len(posed),
        "strategy": chosen["strategy"],
        "misregistered": chosen["misregistered"],
        "attempts": model.attempts,
        "matcher": cfg.matcher,
        "pairs": model.pairs,
        "verified_pairs": _num_verified_pairs(database),
        "pose_check": model.pose_check,
        **model_stats(rec),
        "alignment": alignment.summary(),
        "anchor": model.anchor,
        "marker_adjustment": model.marker_adjustment,
        "keypoint_refinement": model.keypoints,
        "camera": {"model": "PINHOLE", "width": pinhole.width, "height": pinhole.height,
                   "opencv": {"fx": pinhole.fx, "fy": pinhole.fy, "cx": pinhole.cx,
                              "cy": pinhole.cy},
                   "colmap_params": colmap_params(pinhole),
                   "undistorted": camera.has_distortion},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "config": to_dict(cfg),
        "colmap_log": str(colmap_log),
        "pycolmap": pycolmap.__version__,
    }
    return report


def summary(report: dict[str, Any], model: SparseModel, cfg: SfmConfig) -> dict[str, Any]:
    """Log the result and return the stage's summary, from its ``report``."""
    alignment = model.alignment
    log.info("sfm: registered %d/%d frames with %s (%s), %d points, reprojection %.2f px, "
             "alignment residual median %.3f mm max %.3f mm, scale %.5f",
             report["registered"], report["frames"], report["strategy"], cfg.matcher,
             model.rec.num_points3D(),
             report["mean_reprojection_error_px"], alignment.median_mm, alignment.max_mm,
             alignment.scale)
    return {k: report[k] for k in ("frames", "registered", "registered_fraction", "strategy",
                                   "matcher", "points", "mean_reprojection_error_px")} | {
        "alignment_residual_median_mm": report["alignment"]["residual_median_mm"],
        "alignment_residual_max_mm": report["alignment"]["residual_max_mm"],
        "scale": alignment.scale,
    }


def _init_pair_ids(cfg: SfmConfig, ids: dict[str, int]) -> tuple[int, int] | None:
    if not cfg.init_pair or any(n not in ids for n in cfg.init_pair):
        return None
    return ids[cfg.init_pair[0]], ids[cfg.init_pair[1]]


def map_and_align(
    cfg: SfmConfig,
    threads: int,
    database: Path,
    images_dir: Path,
    work_dir: Path,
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
    good attempt registering most frames wins (the earlier one on a tie). The attempts
    work in temporary folders in ``work_dir``; ``timings`` gets each one's seconds."""
    attempts: list[dict[str, Any]] = []
    good: list[Tried] = []
    tried: list[Tried] = []
    forced = _init_pair_ids(cfg, ids)
    names_by_id = {v: k for k, v in ids.items()}

    def attempt(strategy: str, build: Any) -> tuple[bool, bool]:
        """(good, clean): clean = good with no misregistered frame."""
        t = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=work_dir, prefix=".mapping") as tmp:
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
            alignment = align_to_markers(rec, poses, cfg.max_alignment_residual_mm)
            outliers = sorted(n for n, r in alignment.residuals_mm.items()
                              if r > cfg.max_camera_residual_mm)
            if outliers and alignment.median_mm <= cfg.max_alignment_residual_mm:
                log.warning("sfm: %s: %d frames lie more than %g mm from their marker-map "
                            "pose and are dropped as misregistered (%s)", strategy,
                            len(outliers), cfg.max_camera_residual_mm,
                            ", ".join(outliers[:5]) + (" ..." if len(outliers) > 5 else ""))
                deregister_images(rec, outliers)
                alignment = align_to_markers(rec, poses, cfg.max_alignment_residual_mm)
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
        return lambda d: map_from_poses(database, images_dir, d, poses, threads,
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
    ok, clean = attempt(first, lambda d: map_incremental(
        database, images_dir, d, threads, cfg.seed, forced))
    if clean:
        return best()
    if not ok:
        pair = best_initial_pair(database, poses, exclude=[forced] if forced else [])
        if pair is not None:
            log.info("sfm: retrying from the best initial pair %s + %s",
                     names_by_id.get(pair[0]), names_by_id.get(pair[1]))
            ok, clean = attempt("incremental-best-pair", lambda d: map_incremental(
                database, images_dir, d, threads, cfg.seed, pair))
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
