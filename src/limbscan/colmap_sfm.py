"""Structure-from-motion with pycolmap, aligned to the marker frame.

The building blocks of stage D (``limbscan.stages.sfm``), each a short function
over pycolmap's options objects:

* :func:`prepare_images` – the PINHOLE images (and masks) COLMAP sees: links to the
  frames, or cv2-undistorted copies when ``camera.yaml`` has distortion;
* :func:`sift_images` – the copies SIFT reads: background (beyond a margin around the
  mask) set to grey, optionally CLAHE for dark skin;
* :func:`extract_features` – SIFT with the foreground masks, one shared camera whose
  intrinsics stay fixed;
* :func:`match_features` – exhaustive, pose-based pairs (from the marker-map
  cameras: nearby centres looking the same way) or sequential (no loop detection,
  which would download a vocabulary tree);
* :func:`map_incremental`, :func:`best_initial_pair`, :func:`map_from_poses` – the
  mapping strategies tried in turn;
* :func:`align_to_markers` – a RANSAC Sim3 from the SfM frame to the marker frame
  over the camera centres, applied with ``Reconstruction.transform``.
* :func:`adjust_with_markers` – bundle adjustment of the aligned model together with the
  marker corners (constant points, inverse-variance weighted against the features);
  :func:`anchor_to_marker_poses` – the alternative that holds frames at their marker poses.

Pixel conventions: limbscan's intrinsics are OpenCV's (pixel centres at integer
coordinates); COLMAP puts the image corner at (0, 0), so its principal point is
the OpenCV one plus 0.5 px. The written model is a normal COLMAP model.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from limbscan.fileio import read_json, write_text
from limbscan.inputs import CameraIntrinsics
from limbscan.logs import progress
from limbscan.markerfiles import MarkerPose

log = logging.getLogger(__name__)

MIN_IMAGE_POINTS = 15
"""An image with fewer triangulated observations than this does not count as registered."""


def load_intrinsics(path: Path) -> CameraIntrinsics:
    """Read the frames' intrinsics (``01_frames/camera.json``, camera.yaml keys)."""
    data = read_json(path)
    if isinstance(data, dict) and "camera" in data and isinstance(data["camera"], dict):
        data = data["camera"]
    keys = {f for f in CameraIntrinsics.__dataclass_fields__}
    values = {k: v for k, v in data.items() if k in keys}
    return CameraIntrinsics(**values)


def colmap_params(cam: CameraIntrinsics) -> list[float]:
    """PINHOLE parameters in COLMAP's pixel convention (corner at 0, 0)."""
    return [cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5]


def opencv_calibration(cam: pycolmap.Camera) -> np.ndarray:
    """The calibration matrix of a COLMAP camera in OpenCV's pixel convention (pixel
    centres at integers): the inverse of :func:`colmap_params`."""
    K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
    K[:2, 2] -= 0.5
    return K


# --------------------------------------------------------------------------- logging


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[None]:
    """Send COLMAP's (glog) messages to ``path`` instead of the console.

    glog appends a time stamp to the file name it is given; the files it wrote are
    gathered into ``path`` at the end."""
    path.parent.mkdir(parents=True, exist_ok=True)
    before = set(path.parent.glob(path.name + "*"))
    old_also: Any = pycolmap.logging.alsologtostderr
    old_threshold: Any = pycolmap.logging.stderrthreshold
    try:
        pycolmap.logging.alsologtostderr = False
        pycolmap.logging.stderrthreshold = int(pycolmap.logging.FATAL)
        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(path))
        yield
    finally:
        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, "")
        pycolmap.logging.alsologtostderr = old_also
        pycolmap.logging.stderrthreshold = old_threshold
        written = sorted(set(path.parent.glob(path.name + "?*")) - before)
        if written:
            with open(path, "a", encoding="utf-8") as dst:
                for part in written:
                    with contextlib.suppress(OSError):
                        dst.write(part.read_text(encoding="utf-8", errors="replace"))
                        part.unlink()


# --------------------------------------------------------------------------- images


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def prepare_images(
    frames: Sequence[Path],
    masks: Sequence[Path],
    camera: CameraIntrinsics,
    images_dir: Path,
    masks_dir: Path,
) -> CameraIntrinsics:
    """Write the PINHOLE images and masks COLMAP uses; return their intrinsics.

    Frames without distortion are hard-linked (copied across file systems); with
    distortion they are undistorted onto the same K (bilinear for images,
    nearest-neighbour for masks, so masks stay binary)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    masks_dir.mkdir(parents=True, exist_ok=True)
    pinhole = CameraIntrinsics("PINHOLE", camera.width, camera.height,
                               camera.fx, camera.fy, camera.cx, camera.cy)
    maps = None
    if camera.has_distortion:
        maps = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K,
                                           (camera.width, camera.height), cv2.CV_32FC1)
    for frame, mask in progress(list(zip(frames, masks, strict=True)), "sfm: preparing images"):
        if maps is None:
            _link_or_copy(frame, images_dir / frame.name)
            _link_or_copy(mask, masks_dir / frame.name)
            continue
        img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)
        msk = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
        if img is None or msk is None:
            raise OSError(f"cannot read {frame if img is None else mask}")
        und = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # pixels that come from outside the frame are ignored as well
        valid = cv2.remap(np.full(msk.shape, 255, np.uint8), maps[0], maps[1], cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mund = cv2.remap(msk, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)
        mund = np.where((mund > 127) & (valid > 0), 255, 0).astype(np.uint8)
        cv2.imwrite(str(images_dir / frame.name), und)
        cv2.imwrite(str(masks_dir / frame.name), mund)
    return pinhole


# --------------------------------------------------------------------------- features


def sift_images(images_dir: Path, masks_dir: Path, names: Sequence[str], dst: Path,
                blank_margin_px: int, clahe_clip: float, threads: int) -> None:
    """Write ``dst/<name>``: the image SIFT reads (lossless PNG).

    ``clahe_clip > 0``: grey levels through OpenCV's CLAHE with that clip limit (8x8
    tiles), which lifts the texture of dark or low-contrast skin above SIFT's detection
    threshold. ``blank_margin_px >= 0``: every pixel farther than that from the mask set to
    mid grey. COLMAP's CPU SIFT describes every keypoint it detects and drops the masked
    ones only afterwards; on a textured room most of them lie in the background, and they
    also took the ``max_num_features`` budget. On grey there are none, and the margin keeps
    the real surroundings in the descriptors of keypoints near the mask's edge."""
    dst.mkdir(parents=True, exist_ok=True)
    kernel = None
    if blank_margin_px >= 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                           (2 * blank_margin_px + 1, 2 * blank_margin_px + 1))

    def one(name: str) -> None:
        img = cv2.imread(str(images_dir / name), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise OSError(f"cannot read {images_dir / name}")
        if clahe_clip > 0:
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
            img = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(8, 8)).apply(img)
        if kernel is not None:
            msk = cv2.imread(str(masks_dir / name), cv2.IMREAD_GRAYSCALE)
            if msk is None:
                raise OSError(f"cannot read {masks_dir / name}")
            keep = cv2.dilate((msk > 127).astype(np.uint8), kernel) > 0
            img[~keep] = 128 if img.dtype == np.uint8 else 32768  # 8- or 16-bit frames
        if not cv2.imwrite(str(dst / name), img, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"cannot write {dst / name}")

    with ThreadPoolExecutor(max(1, threads)) as pool:
        list(pool.map(one, names))


def extract_features(
    database: Path,
    images_dir: Path,
    names: Sequence[str],
    mask_view: Path | None,
    camera: CameraIntrinsics,
    max_image_size: int,
    max_num_features: int,
    threads: int,
    peak_threshold: float = 0.02 / 3,
    first_octave: int = -1,
) -> None:
    """SIFT on ``names`` into a new database, one shared PINHOLE camera."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{p:.10g}" for p in colmap_params(camera))
    if mask_view is not None:
        reader.mask_path = str(mask_view)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.num_threads = threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_num_features
    extraction.sift.peak_threshold = peak_threshold
    extraction.sift.first_octave = first_octave
    pycolmap.extract_features(database, images_dir, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)


# --------------------------------------------------------------------------- matching


def pose_pairs(names: Sequence[str], poses: dict[str, MarkerPose], neighbours: int,
               max_angle_deg: float = 60.0) -> list[tuple[str, str]]:
    """Image pairs to match, from the marker-map camera poses.

    Each posed image is paired with its ``neighbours`` nearest camera centres among
    those whose viewing directions differ by less than ``max_angle_deg`` (they see
    the same side of the limb). Images without a marker pose are paired with their
    neighbours in frame order (half before, half after) and with the posed
    images nearest to those in frame order."""
    pairs: set[tuple[str, str]] = set()
    posed = [n for n in names if n in poses]
    if posed:
        centres = np.array([poses[n].centre for n in posed])
        axes = np.array([poses[n].axis for n in posed])
        dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        cos = np.clip(axes @ axes.T, -1.0, 1.0)
        dist[cos < np.cos(np.radians(max_angle_deg))] = np.inf
        np.fill_diagonal(dist, np.inf)
        for i in range(len(posed)):
            order = np.argsort(dist[i])[:neighbours]
            for j in order:
                if np.isfinite(dist[i, j]):
                    a, b = sorted((posed[i], posed[int(j)]))
                    pairs.add((a, b))
    half = max(1, neighbours // 2)
    for i, name in enumerate(names):
        if name in poses:
            continue
        for j in range(max(0, i - half), min(len(names), i + half + 1)):
            if j != i:
                a, b = sorted((name, names[j]))
                pairs.add((a, b))
    return sorted(pairs)


def _matching_options(threads: int) -> pycolmap.FeatureMatchingOptions:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = threads
    opts.use_gpu = False
    return opts


def match_features(
    database: Path,
    matcher: str,
    names: Sequence[str],
    poses: dict[str, MarkerPose],
    neighbours: int,
    threads: int,
    pairs_file: Path,
    max_pair_angle_deg: float = 60.0,
) -> int:
    """Match and verify image pairs in ``database``; return the number of pairs tried."""
    verification = pycolmap.TwoViewGeometryOptions()
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=_matching_options(threads),
                                  verification_options=verification, device=pycolmap.Device.cpu)
        n = len(names)
        return n * (n - 1) // 2
    if matcher == "sequential":
        seq = pycolmap.SequentialPairingOptions()
        seq.overlap = neighbours
        seq.quadratic_overlap = False
        seq.loop_detection = False  # loop detection downloads a vocabulary tree
        pycolmap.match_sequential(database, matching_options=_matching_options(threads),
                                  pairing_options=seq, verification_options=verification,
                                  device=pycolmap.Device.cpu)
        n = len(names)
        return sum(min(neighbours, n - 1 - i) for i in range(n))
    if matcher == "poses":
        pairs = pose_pairs(names, poses, neighbours, max_pair_angle_deg)
        write_text(pairs_file, "".join(f"{a} {b}\n" for a, b in pairs))
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = pairs_file
        pycolmap.match_image_pairs(database, matching_options=_matching_options(threads),
                                   pairing_options=imported, verification_options=verification,
                                   device=pycolmap.Device.cpu)
        return len(pairs)
    raise ValueError(f"unknown matcher {matcher!r}")


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def filter_matches_by_poses(database: Path, poses: dict[str, MarkerPose], max_error_px: float,
                            min_inliers: int = 15) -> dict[str, int]:
    """Drop verified matches that contradict the marker-map poses.

    For a pair of frames that both have a marker pose, the relative pose fixes the
    epipolar geometry; inlier matches whose Sampson distance to it exceeds
    ``max_error_px`` are removed, and a pair left with fewer than ``min_inliers`` is
    deleted. COLMAP's own verification cannot tell a marker from an identical-looking
    one elsewhere on the ring (both are consistent with some two-view geometry of the
    plane); the marker poses can. Returns counts of pairs/matches checked and removed."""
    stats = {"pairs_checked": 0, "pairs_removed": 0, "matches_checked": 0, "matches_removed": 0}
    db = pycolmap.Database.open(database)
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        images = {img.image_id: img for img in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        keypoints: dict[int, np.ndarray] = {}
        updates: list[tuple[int, int, Any | None]] = []
        for pair_id, geom in zip(pair_ids, geometries, strict=True):
            i1, i2 = (int(v) for v in pycolmap.pair_id_to_image_pair(pair_id))
            p1, p2 = poses.get(images[i1].name), poses.get(images[i2].name)
            matches = np.asarray(geom.inlier_matches)
            if p1 is None or p2 is None or len(matches) == 0:
                continue
            for i in (i1, i2):
                if i not in keypoints:
                    keypoints[i] = np.asarray(db.read_keypoints(i))[:, :2]
            K1 = cameras[images[i1].camera_id].calibration_matrix()
            K2 = cameras[images[i2].camera_id].calibration_matrix()
            R = p2.R @ p1.R.T
            t = p2.t - R @ p1.t
            F = np.linalg.inv(K2).T @ _skew(t) @ R @ np.linalg.inv(K1)
            x1 = np.column_stack([keypoints[i1][matches[:, 0]], np.ones(len(matches))])
            x2 = np.column_stack([keypoints[i2][matches[:, 1]], np.ones(len(matches))])
            Fx1 = x1 @ F.T
            Ftx2 = x2 @ F
            num = np.einsum("ij,ij->i", x2, Fx1) ** 2
            den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
            keep = num / np.maximum(den, 1e-12) <= max_error_px ** 2
            stats["pairs_checked"] += 1
            stats["matches_checked"] += len(matches)
            stats["matches_removed"] += int((~keep).sum())
            if keep.all():
                continue
            if keep.sum() < min_inliers:
                updates.append((i1, i2, None))
                stats["pairs_removed"] += 1
            else:
                geom.inlier_matches = matches[keep]
                updates.append((i1, i2, geom))
        for i1, i2, g in updates:
            if g is None:
                db.delete_two_view_geometry(i1, i2)
            else:
                db.update_two_view_geometry(i1, i2, g)
    finally:
        db.close()
    return stats


# --------------------------------------------------------------------------- mapping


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


# --------------------------------------------------------------------------- alignment


@dataclass
class Alignment:
    """Sim3 from the SfM frame to the marker frame and its camera-centre residuals (mm)."""

    sim3: pycolmap.Sim3d | None
    residuals_mm: dict[str, float] = field(default_factory=dict)
    method: str = ""

    @property
    def median_mm(self) -> float:
        return float(np.median(list(self.residuals_mm.values()))) if self.residuals_mm else np.inf

    @property
    def max_mm(self) -> float:
        return float(np.max(list(self.residuals_mm.values()))) if self.residuals_mm else np.inf

    @property
    def scale(self) -> float:
        return float(self.sim3.scale) if self.sim3 is not None else float("nan")

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "method": self.method,
            "common_images": len(self.residuals_mm),
            "residual_median_mm": round(self.median_mm, 4) if self.residuals_mm else None,
            "residual_max_mm": round(self.max_mm, 4) if self.residuals_mm else None,
            "scale": self.scale,
        }
        if self.sim3 is not None:
            out["matrix"] = np.asarray(self.sim3.matrix()).tolist()
        return out


def camera_centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {img.name: np.asarray(img.projection_center()) for img in rec.images.values()
            if img.has_pose}


def centre_residuals(rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose]
                     ) -> dict[str, float]:
    return {name: float(np.linalg.norm(c - poses[name].centre))
            for name, c in camera_centres(rec).items() if name in poses}


def align_to_markers(rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose],
                     ransac_max_error_mm: float, min_common: int = 3) -> Alignment:
    """Estimate the SfM -> marker-frame Sim3 from camera centres and apply it to ``rec``.

    RANSAC (``align_reconstruction_to_locations``, inlier threshold in mm) first;
    if it finds no model, a least-squares Sim3 over all common centres, so the
    residual can still be reported. ``rec`` is transformed in place only when a
    Sim3 was found."""
    centres = camera_centres(rec)
    names = [n for n in centres if n in poses]
    if len(names) < min_common:
        return Alignment(None, {}, "none")
    tgt = np.array([poses[n].centre for n in names])
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = ransac_max_error_mm
    ransac.min_inlier_ratio = 0.3
    ransac.random_seed = 0
    sim3 = pycolmap.align_reconstruction_to_locations(rec, names, tgt, min_common, ransac)
    method = "ransac"
    if sim3 is None:
        src = np.array([centres[n] for n in names])
        sim3 = pycolmap.estimate_sim3d(src, tgt)
        method = "least-squares"
    if sim3 is None:
        return Alignment(None, {}, "failed")
    rec.transform(sim3)
    return Alignment(sim3, centre_residuals(rec, poses), method)


# --------------------------------------------------------------------------- outputs


def model_stats(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    return {
        "registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": round(float(rec.compute_mean_reprojection_error()), 4),
        "mean_track_length": round(float(rec.compute_mean_track_length()), 3),
        "mean_observations_per_image": round(float(rec.compute_mean_observations_per_reg_image()),
                                             2),
    }


def write_model(rec: pycolmap.Reconstruction, binary_dir: Path, text_dir: Path,
                points_ply: Path) -> None:
    binary_dir.mkdir(parents=True, exist_ok=True)
    text_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(binary_dir))
    rec.write_text(str(text_dir))
    rec.export_PLY(str(points_ply))


def rings(heights: np.ndarray, gap_mm: float = 25.0) -> np.ndarray:
    """Ring index of each camera: cameras grouped by height, a new ring at each gap."""
    order = np.argsort(heights)
    labels = np.zeros(len(heights), dtype=int)
    ring = 0
    for k in range(1, len(order)):
        if heights[order[k]] - heights[order[k - 1]] > gap_mm:
            ring += 1
        labels[order[k]] = ring
    return labels


def plot_model(rec: pycolmap.Reconstruction, path: Path, max_points: int = 20000) -> None:
    """Camera centres (coloured by ring) and sparse points, in the marker frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = camera_centres(rec)
    centres = np.array([by_name[n] for n in sorted(by_name)]).reshape(-1, 3)
    xyz = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(0).choice(len(xyz), max_points, replace=False)]
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    if len(xyz):
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], s=0.3, c="0.4", alpha=0.5, label="points")
    if len(centres):
        ax.plot(centres[:, 0], centres[:, 1], centres[:, 2], lw=0.4, c="0.6")
        labels = rings(centres[:, 2])
        cmap = plt.get_cmap("tab10")
        for ring in np.unique(labels):
            sel = labels == ring
            ax.scatter(centres[sel, 0], centres[sel, 1], centres[sel, 2], s=14,
                       color=cmap(int(ring) % 10), label=f"ring {ring + 1}")
        ax.legend(loc="upper left", fontsize=8, markerscale=2)
    allp = np.vstack([a for a in (xyz, centres) if len(a)]) if (len(xyz) or len(centres)) else None
    if allp is not None:
        mid = (allp.max(0) + allp.min(0)) / 2
        r = (allp.max(0) - allp.min(0)).max() / 2
        ax.set_xlim(mid[0] - r, mid[0] + r)
        ax.set_ylim(mid[1] - r, mid[1] + r)
        ax.set_zlim(mid[2] - r, mid[2] + r)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{rec.num_reg_images()} cameras, {rec.num_points3D()} points (marker frame)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(suffix=".png", dir=path.parent, delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        fig.savefig(tmp_path, dpi=110)
        tmp_path.chmod(0o644)
        os.replace(tmp_path, path)
    finally:
        plt.close(fig)
        tmp_path.unlink(missing_ok=True)


# --------------------------------------------------------------------------- evaluation


def load_truth_centres(path: Path) -> dict[str, np.ndarray]:
    """Camera centres of a synthetic scan's ``ground_truth/cameras.json``, keyed by frame name."""
    from limbscan.scanfolder import frame_name

    data = read_json(path)
    out = {}
    for entry in data["frames"]:
        R = np.asarray(entry["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(entry["t"], dtype=np.float64).reshape(3)
        out[frame_name(int(entry["index"]))] = -R.T @ t
    return out


def ground_truth_errors(rec: pycolmap.Reconstruction, truth_centres: dict[str, np.ndarray],
                        limb_mesh: Path | None = None, min_height_mm: float = 3.0,
                        max_surface_mm: float = 10.0) -> dict[str, Any]:
    """Accuracy of an aligned model against a synthetic scan's ground truth.

    Camera centres: distance to the true centres (mm). Scale error: ``|s - 1|`` of the
    least-squares Sim3 from the model's centres to the true ones. Points: unsigned
    distance to the true limb surface of the points above ``min_height_mm`` (off the
    base) and within ``max_surface_mm`` of it (so stray base points do not count)."""
    centres = camera_centres(rec)
    names = sorted(n for n in centres if n in truth_centres)
    out: dict[str, Any] = {"frames_compared": len(names)}
    if len(names) >= 3:
        src = np.array([centres[n] for n in names])
        tgt = np.array([truth_centres[n] for n in names])
        err = np.linalg.norm(src - tgt, axis=1)
        sim3 = pycolmap.estimate_sim3d(src, tgt)
        out.update(centre_error_median_mm=float(np.median(err)),
                   centre_error_max_mm=float(err.max()),
                   scale_error_pct=(abs(float(sim3.scale) - 1.0) * 100.0
                                    if sim3 is not None else None))
    if limb_mesh is not None and rec.num_points3D():
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(limb_mesh)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        xyz = np.array([p.xyz for p in rec.points3D.values()])
        xyz = xyz[xyz[:, 2] > min_height_mm]
        if len(xyz):
            d = scene.compute_distance(o3d.core.Tensor.from_numpy(xyz.astype(np.float32))).numpy()
            near = d[d < max_surface_mm]
            out.update(limb_points=len(near),
                       limb_point_distance_median_mm=(float(np.median(near)) if len(near)
                                                      else None),
                       limb_point_distance_p90_mm=(float(np.percentile(near, 90)) if len(near)
                                                   else None))
    return out
