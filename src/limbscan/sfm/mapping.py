"""The mapping strategies of stage D: COLMAP's incremental mapper (from its own or a
chosen initial pair) and triangulation from the marker-map poses."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap

from limbscan.records import MarkerPose
from limbscan.sfm.adjust import drop_weak_images, refine_model


def pipeline_options(threads: int, seed: int, min_model_size: int = 3
                     ) -> pycolmap.IncrementalPipelineOptions:
    """Incremental mapping with the intrinsics held fixed."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = False
    opts.mapper.abs_pose_refine_extra_params = False
    opts.num_threads = threads
    opts.random_seed = seed
    opts.min_model_size = min_model_size
    opts.extract_colors = True
    return opts


def largest(models: dict[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction | None:
    if not models:
        return None
    return max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


def map_incremental(
    database: Path,
    images_dir: Path,
    out_dir: Path,
    threads: int,
    seed: int,
    init_pair: tuple[int, int] | None = None,
) -> pycolmap.Reconstruction | None:
    """COLMAP's incremental mapper, then :func:`refine_model`; the largest model, or None."""
    opts = pipeline_options(threads, seed)
    if init_pair is not None:
        opts.init_image_id1, opts.init_image_id2 = int(init_pair[0]), int(init_pair[1])
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, images_dir, out_dir, options=opts)
    rec = largest(models)
    if rec is not None:
        refine_model(rec, threads)
    return rec


def database_images(database: Path) -> dict[str, int]:
    """Image name -> image id in ``database``."""
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        return {img.name: img.image_id for img in db.read_all_images()}


def best_initial_pair(database: Path, poses: dict[str, MarkerPose],
                      min_angle_deg: float = 8.0, max_angle_deg: float = 45.0,
                      exclude: Sequence[tuple[int, int]] = ()) -> tuple[int, int] | None:
    """The verified pair with the most inliers whose marker-map cameras see the limb
    from directions ``min_angle_deg``-``max_angle_deg`` apart (a well-conditioned start);
    without poses for a pair, only its inlier count counts."""
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    skip = {tuple(sorted(p)) for p in exclude}
    best: tuple[float, tuple[int, int]] | None = None
    for pair_id, geom in zip(pair_ids, geometries, strict=True):
        i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
        if (min(i1, i2), max(i1, i2)) in skip:
            continue
        inliers = len(geom.inlier_matches)
        if inliers < 30:
            continue
        score = float(inliers)
        p1, p2 = poses.get(names.get(i1, "")), poses.get(names.get(i2, ""))
        if p1 is not None and p2 is not None:
            angle = np.degrees(np.arccos(np.clip(p1.axis @ p2.axis, -1.0, 1.0)))
            if not min_angle_deg <= angle <= max_angle_deg:
                continue
        if best is None or score > best[0]:
            best = (score, (int(i1), int(i2)))
    return best[1] if best else None


def map_from_poses(
    database: Path,
    images_dir: Path,
    out_dir: Path,
    poses: dict[str, MarkerPose],
    threads: int,
    seed: int,
    refine: bool = True,
) -> pycolmap.Reconstruction | None:
    """Triangulate with the marker-map poses, then (``refine``) bundle-adjust poses and
    points (intrinsics fixed); images with too few points are deregistered."""
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        cameras = db.read_all_cameras()
        images = db.read_all_images()
    if not cameras:
        return None
    rec = pycolmap.Reconstruction()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    n_posed = 0
    for img in images:
        pose = poses.get(img.name)
        if pose is None:
            continue
        image = pycolmap.Image(name=img.name, camera_id=img.camera_id, image_id=img.image_id)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t.reshape(3, 1))
        rec.add_image_with_trivial_frame(image, cam_from_world)
        n_posed += 1
    if n_posed < 2:
        return None
    opts = pipeline_options(threads, seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.triangulate_points(rec, database, images_dir, out_dir, clear_points=True,
                                      options=opts, refine_intrinsics=False)
    if refine:
        refine_model(rec, threads)
    drop_weak_images(rec)
    return rec if rec.num_reg_images() >= 2 else None
