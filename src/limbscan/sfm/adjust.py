"""Bundle adjustments of a sparse model (stage D): robust global refinement, points with
the poses held, frames anchored at their marker-map poses, and the joint adjustment
with the marker corners; residuals and deregistration of weak or wrong images."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pycolmap

from limbscan.records import MarkerPose
from limbscan.sfm.align import centre_residuals

MIN_IMAGE_POINTS = 15
"""An image with fewer triangulated observations than this does not count as registered."""


def robust_ba_options(threads: int, loss_scale_px: float) -> pycolmap.BundleAdjustmentOptions:
    """Bundle-adjustment options: intrinsics fixed, Cauchy loss of ``loss_scale_px``; the
    solver stops when an iteration improves the cost by less than 1e-6 (Ceres' default;
    COLMAP's 0 iterates to the gradient tolerance: on the tt-conical video the corner
    adjustment took 21 s instead of 7 s for the same poses to 0.1 um)."""
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_principal_point = False
    ba.refine_extra_params = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    ba.ceres.loss_function_scale = loss_scale_px
    ba.ceres.solver_options.num_threads = threads
    ba.ceres.solver_options.function_tolerance = 1e-6
    return ba


def refine_model(rec: pycolmap.Reconstruction, threads: int, loss_scale_px: float = 1.0) -> None:
    """Global bundle adjustment of poses and points with a Cauchy loss (intrinsics fixed).

    COLMAP's mapper ends with a plain least-squares global BA; a robust loss keeps
    the residual mismatches of a few frames (motion blur, bad tracks) from pulling
    the poses of the others (on the ci synthetic scans it halves the camera-centre
    error)."""
    pycolmap.bundle_adjustment(rec, robust_ba_options(threads, loss_scale_px))


def _ba_config(rec: pycolmap.Reconstruction, held_frames: Iterable[int] = (),
               points: Iterable[int] | None = None) -> pycolmap.BundleAdjustmentConfig:
    """A bundle-adjustment problem over every registered image of ``rec``: intrinsics
    held, the poses of the frames ``held_frames`` held, the 3D points ``points`` (default:
    all of ``rec``'s) free."""
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        cfg.add_image(image_id)
    for frame_id in held_frames:
        cfg.set_constant_rig_from_world_pose(frame_id)
    for camera_id in rec.cameras:
        cfg.set_constant_cam_intrinsics(camera_id)
    for point_id in (rec.points3D if points is None else points):
        cfg.add_variable_point(point_id)
    return cfg


def adjust_points(rec: pycolmap.Reconstruction, threads: int, loss_scale_px: float = 1.0) -> bool:
    """Bundle-adjust the 3D points of ``rec`` with every pose and the intrinsics held
    (Cauchy loss): the points re-triangulated from the keypoints as they are. True when
    Ceres' solution is usable."""
    held = [rec.image(image_id).frame_id for image_id in rec.reg_image_ids()]
    summary = pycolmap.create_default_bundle_adjuster(
        robust_ba_options(threads, loss_scale_px), _ba_config(rec, held), rec).solve()
    return bool(summary.is_solution_usable())


def anchor_to_marker_poses(rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose],
                           names: set[str], threads: int, loss_scale_px: float = 1.0
                           ) -> dict[str, Any]:
    """Hold the registered frames called ``names`` at their marker-map poses and
    bundle-adjust the points and the other frames' poses (Cauchy loss, intrinsics fixed).

    ``rec`` must already be in the marker frame (mm). On the synthetic scans the marker
    map's poses (tens of tags seen at once, the known tag size) are more accurate than
    the feature-only bundle adjustment's, which lets low, grazing frames drift by
    millimetres; the anchor also fixes the gauge, so no scale drift remains."""
    held = []
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        pose = poses.get(image.name)
        if image.name in names and pose is not None:
            frame = rec.frame(image.frame_id)
            frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t.reshape(3, 1))
            held.append(image.frame_id)
    fixed = len(held)
    cfg = _ba_config(rec, held)
    ba = robust_ba_options(threads, loss_scale_px)
    summary = pycolmap.create_default_bundle_adjuster(ba, cfg, rec).solve()
    residuals = centre_residuals(rec, poses)
    values = list(residuals.values()) or [0.0]
    return {"frames_fixed": fixed, "frames_free": int(rec.num_reg_images()) - fixed,
            "centre_residual_median_mm": round(float(np.median(values)), 4),
            "centre_residual_max_mm": round(float(np.max(values)), 4),
            "usable": bool(summary.is_solution_usable())}


def _triangulated(rec: pycolmap.Reconstruction, image: pycolmap.Image
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The image's triangulated observations: keypoints (N x 2, COLMAP pixels) and their
    3D points (N x 3)."""
    obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
    return (np.array([o[0] for o in obs], np.float64).reshape(-1, 2),
            np.array([o[1] for o in obs], np.float64).reshape(-1, 3))


def _pixel_errors(camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                  xy: np.ndarray) -> np.ndarray:
    """Distances (px) from the projections of world points ``X`` (N x 3) by a camera at
    x_cam = R X + t to their observations ``xy`` (N x 2, COLMAP pixels)."""
    uv = np.asarray(camera.img_from_cam(X @ R.T + t))
    return np.asarray(np.linalg.norm(uv[:, :2] - xy, axis=1))


def _feature_residuals(rec: pycolmap.Reconstruction) -> np.ndarray:
    """Reprojection errors (px) of every triangulated observation."""
    errors = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        xy, X = _triangulated(rec, image)
        T = image.cam_from_world().matrix()
        errors.append(_pixel_errors(rec.cameras[image.camera_id], T[:, :3], T[:, 3], X, xy))
    return np.concatenate(errors) if errors else np.zeros(0)


def marker_residuals(rec: pycolmap.Reconstruction, observations: dict[str, dict[int, np.ndarray]],
                     corners_mm: dict[int, np.ndarray]) -> np.ndarray:
    """Reprojection errors (px) of the marker corners seen in the registered images, at the
    images' poses in ``rec`` (marker frame) and the map's corner positions."""
    errors = []
    for image in rec.images.values():
        tags = observations.get(image.name)
        if not image.has_pose or not tags:
            continue
        T = image.cam_from_world().matrix()
        cam = rec.cameras[image.camera_id]
        errors += [_pixel_errors(cam, T[:, :3], T[:, 3], corners_mm[tag], xy + 0.5)
                   for tag, xy in tags.items() if tag in corners_mm]
    return np.concatenate(errors) if errors else np.zeros(0)


def _add_marker_corners(rec: pycolmap.Reconstruction, observations: dict[str, dict[int, np.ndarray]],
                        corners_mm: dict[int, np.ndarray], weight: int) -> list[int]:
    """Add the map's tag corners to ``rec`` as 3D points observed ``weight`` times by each
    registered image that saw them (appended keypoints); return their point ids."""
    tracks: dict[tuple[int, int], pycolmap.Track] = {}
    for image in rec.images.values():
        tags = observations.get(image.name)
        if not image.has_pose or not tags:
            continue
        points2D = image.points2D
        for tag, xy in tags.items():
            if tag not in corners_mm:
                continue
            for k in range(4):
                track = tracks.setdefault((tag, k), pycolmap.Track())
                for _ in range(weight):
                    track.add_element(image.image_id, len(points2D))
                    points2D.append(pycolmap.Point2D(xy[k] + 0.5))  # COLMAP pixel convention
    ids = []
    for (tag, k), track in sorted(tracks.items()):
        if len({el.image_id for el in track.elements}) >= 2:
            ids.append(rec.add_point3D(corners_mm[tag][k], track))
    return ids


def _rms(errors: np.ndarray, clip_px: float = 4.0) -> float:
    """RMS of reprojection errors clipped at ``clip_px`` (1.0 when there are none)."""
    return float(np.sqrt(np.mean(np.minimum(errors, clip_px) ** 2))) if len(errors) else 1.0


def adjust_with_markers(rec: pycolmap.Reconstruction, observations: dict[str, dict[int, np.ndarray]],
                        corners_mm: dict[int, np.ndarray], threads: int, rounds: int = 3,
                        max_weight: int = 64, loss_scale_px: float = 1.0,
                        weight_tolerance: float = 0.25) -> dict[str, Any]:
    """Bundle-adjust all poses and points together with the marker corners each image saw.

    ``rec`` must already be in the marker frame (mm). The map's tag corners enter as
    constant 3D points, so the markers hold the metric scale and the frame, and the
    features tie the frames to one another: a low frame that sees two grazing tags is
    placed by its features, and a frame with few features by its tags. COLMAP's
    bundle adjuster weighs every observation alike, so a corner observation is
    entered ``w`` times, ``w = (feature RMS / corner RMS)^2`` (inverse-variance
    weighting of the two kinds), from the residuals of the model as given for the
    first round and of the previous round after that; up to ``rounds`` rounds, ending
    when the weight changes by less than ``weight_tolerance`` (a model triangulated
    from the marker-map poses starts near the right weight and takes one round; an
    incremental model, whose poses miss the corners by more, two). Cauchy loss,
    intrinsics fixed. ``rec``'s poses and points are updated in place; its keypoints
    are left as they were."""

    def weight_of(f_rms: float, m_rms: float) -> int:
        return int(np.clip(round((f_rms / max(m_rms, 1e-3)) ** 2), 1, max_weight))

    weight = weight_of(_rms(_feature_residuals(rec)), _rms(marker_residuals(rec, observations, corners_mm)))
    history = []
    corner_ids: list[int] = []
    for _ in range(rounds):
        work = pycolmap.Reconstruction(rec)
        corner_ids = _add_marker_corners(work, observations, corners_mm, weight)
        if not corner_ids:
            return {"rounds": 0, "corner_points": 0, "history": [], "corner_rms_px": None,
                    "feature_rms_px": None}
        cfg = _ba_config(work, points=rec.points3D)
        for point_id in corner_ids:
            cfg.add_constant_point(point_id)
        summary = pycolmap.create_default_bundle_adjuster(
            robust_ba_options(threads, loss_scale_px), cfg, work).solve()
        for image_id in rec.reg_image_ids():
            frame_id = rec.image(image_id).frame_id
            rec.frame(frame_id).rig_from_world = work.frame(frame_id).rig_from_world
        for point_id in rec.points3D:
            rec.point3D(point_id).xyz = work.point3D(point_id).xyz
        f_rms = _rms(_feature_residuals(rec))
        m_rms = _rms(marker_residuals(rec, observations, corners_mm))
        history.append({"weight": weight, "feature_rms_px": round(f_rms, 4),
                        "corner_rms_px": round(m_rms, 4),
                        "usable": bool(summary.is_solution_usable())})
        new = weight_of(f_rms, m_rms)
        if abs(new - weight) <= weight_tolerance * weight:
            break
        weight = new
    return {"rounds": len(history), "corner_points": len(corner_ids), "history": history,
            "corner_rms_px": history[-1]["corner_rms_px"],
            "feature_rms_px": history[-1]["feature_rms_px"]}


def reprojection_at_pose(rec: pycolmap.Reconstruction, name: str, pose: MarkerPose
                         ) -> float | None:
    """Median reprojection error (px) of the registered image ``name``'s triangulated
    observations were the image at ``pose`` (None: not registered, or no points)."""
    image = next((im for im in rec.images.values() if im.name == name and im.has_pose), None)
    if image is None:
        return None
    xy, X = _triangulated(rec, image)
    if not len(xy):
        return None
    return float(np.median(_pixel_errors(rec.cameras[image.camera_id], pose.R, pose.t, X, xy)))


def deregister_images(rec: pycolmap.Reconstruction, names: Sequence[str]) -> None:
    """Deregister the images called ``names`` (their points lose those observations)."""
    wanted = set(names)
    for image_id in list(rec.reg_image_ids()):
        image = rec.image(image_id)
        if image.name in wanted:
            rec.deregister_frame(image.frame_id)


def drop_weak_images(rec: pycolmap.Reconstruction, min_points: int = MIN_IMAGE_POINTS) -> None:
    """Deregister images that see fewer than ``min_points`` triangulated points."""
    for image_id in list(rec.reg_image_ids()):
        image = rec.image(image_id)
        if image.num_points3D < min_points:
            rec.deregister_frame(image.frame_id)
