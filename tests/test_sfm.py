"""Stage D `sfm`: end-to-end accuracy on a rendered scene, retry path, error paths, helpers.

The scene (:mod:`limbscan.synth.scenes.raycast`) is rendered once per session: 20 frames at
480x270 on two rings around a textured limb on a textured base, with marker-map
poses perturbed by ~0.3 mm / 0.05 deg like a real marker map.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
import pytest

from limbscan.config import PipelineConfig, overlay
from limbscan.errors import ConfigError, StageError
from limbscan.inputs import CameraIntrinsics, inspect_folder
from limbscan.records import MarkerPose
from limbscan.runner import STAGES, Stage, read_done, run_pipeline
from limbscan.scanfolder import STAGE_FOLDERS, ScanFolder
from limbscan.sfm.features import extract_features
from limbscan.sfm.images import prepare_images, sift_images
from limbscan.sfm.matching import filter_matches_by_poses, pose_pairs
from limbscan.stages.sfm import reconstruct_sparse
from limbscan.synth.scenes.raycast import (
    CX,
    CY,
    FX,
    FY,
    HEIGHT,
    WIDTH,
    Scene,
    base_mesh,
    limb_mesh,
    ring_cameras,
    write_scan,
)
from limbscan.validation.sfm_truth import ground_truth_errors, load_truth_centres

FAST = {"max_image_size": 480, "max_num_features": 2048}


@pytest.fixture(scope="session")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered scan with finished 01_frames, 02_masks, 03_markers (read-only use)."""
    root = tmp_path_factory.mktemp("sfm_scene")
    scene = Scene(limb_mesh(), base_mesh())
    write_scan(root, ring_cameras(), scene)
    limb_mesh().export(root / "limb.ply")
    return root


def copy_scan(rendered: Path, dst: Path) -> ScanFolder:
    """A private copy of the rendered scan (input folder + upstream stage folders)."""
    shutil.copytree(rendered / "scan", dst / "scan")
    scan = ScanFolder(dst / "scan", dst / "work")
    scan.create()
    for stage in ("frames", "masks", "markers"):
        shutil.copytree(rendered / "work" / STAGE_FOLDERS[stage], scan.final_stage_dir(stage))
    return scan


def config(**sfm: Any) -> PipelineConfig:
    return overlay(PipelineConfig(), {"sfm": {**FAST, **sfm}}, "test")


def run_sfm(scan: ScanFolder, cfg: PipelineConfig) -> dict[str, Any]:
    with scan.building("sfm"):
        summary = reconstruct_sparse(scan, cfg, inspect_folder(scan.input_dir))
    return summary


def report(scan: ScanFolder) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(scan.sfm_report.read_text())
    return data


# --------------------------------------------------------------------------- end to end


def _copier(src_root: Path, stage: str) -> Callable[..., dict[str, Any]]:
    def run(scan: ScanFolder, config: PipelineConfig, scan_input: Any) -> dict[str, Any]:
        src = src_root / "work" / STAGE_FOLDERS[stage]
        shutil.copytree(src, scan.stage_dir(stage), dirs_exist_ok=True)
        return {"copied": stage}
    return run


@pytest.mark.slow
def test_sfm_end_to_end_metric_accuracy(rendered: Path, tmp_path: Path) -> None:
    """Through the runner: registered, metric, on the surface, PINHOLE with fixed K."""
    shutil.copytree(rendered / "scan", tmp_path / "scan")
    scan = ScanFolder(tmp_path / "scan", tmp_path / "work")
    sfm_stage = next(s for s in STAGES if s.name == "sfm")
    stages = [Stage(name, _copier(rendered, name), (name,)) for name in
              ("frames", "masks", "markers")] + [sfm_stage]
    # the marker-map poses carry 0.3 mm of made-up noise and serve only the alignment;
    # the bundle adjustment holds the (virtual) tags' corners
    cfg = config()
    outcomes = run_pipeline(scan, cfg, inspect_folder(scan.input_dir), stages=stages)
    assert [o.status for o in outcomes] == ["ran"] * 4
    done = read_done(scan, "sfm")
    assert done is not None and done["summary"]["registered"] == 20

    rep = report(scan)
    assert rep["registered_fraction"] >= 0.95
    assert rep["strategy"] == "incremental" and rep["misregistered"] == []
    assert rep["mean_reprojection_error_px"] < 1.0
    assert rep["alignment"]["residual_median_mm"] < 1.0
    joint = rep["marker_adjustment"]
    assert joint["corner_points"] >= 40 and 1 <= joint["rounds"] <= 3
    last = joint["history"][-1]
    assert last["weight"] > 1  # corners are more precise than features
    settled = (last["feature_rms_px"] / last["corner_rms_px"]) ** 2
    assert joint["rounds"] == 3 or abs(settled - last["weight"]) <= 0.25 * last["weight"] + 0.5
    assert joint["corner_rms_px"] < 0.2
    assert set(rep["timings_s"]) >= {"extract_s", "match_s", "total_s"}
    assert scan.sfm_plot.is_file() and scan.sfm_points.is_file()
    assert (scan.sfm_model_txt_dir / "images.txt").is_file()
    assert scan.tool_log("sfm", "colmap").stat().st_size > 0

    rec = pycolmap.Reconstruction(scan.sfm_model_dir)
    assert rec.num_cameras() == 1
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (WIDTH, HEIGHT)
    np.testing.assert_allclose(cam.params, [FX, FY, CX + 0.5, CY + 0.5], atol=1e-9)
    names = {img.name for img in rec.images.values()}
    assert names == {p.name for p in scan.frame_paths()}
    assert all((scan.sfm_images_dir / n).is_file() and (scan.sfm_masks_dir / n).is_file()
               for n in names)

    # the marker-pose check keeps matches consistent with the poses, drops a wrong frame's
    db_copy = tmp_path / "check.db"
    shutil.copy(scan.sfm_database, db_copy)
    poses = scan.load_marker_poses()
    stats = filter_matches_by_poses(db_copy, poses, 4.0)
    assert stats["pairs_checked"] >= 40
    assert stats["pairs_removed"] <= 0.1 * stats["pairs_checked"]
    assert stats["matches_removed"] < 0.05 * stats["matches_checked"]
    bad = "frame_000070.png"

    def inliers_of_bad() -> int:
        db = pycolmap.Database.open(db_copy)
        try:
            bad_id = next(img.image_id for img in db.read_all_images() if img.name == bad)
            pair_ids, geoms = db.read_two_view_geometries()
            return sum(len(g.inlier_matches) for p, g in zip(pair_ids, geoms, strict=True)
                       if bad_id in pycolmap.pair_id_to_image_pair(p))
        finally:
            db.close()

    before = inliers_of_bad()
    turn = cv2.Rodrigues(np.radians([8.0, 8.0, 0.0]))[0]
    poses[bad] = MarkerPose(turn @ poses[bad].R, poses[bad].t)
    stats = filter_matches_by_poses(db_copy, poses, 4.0)
    assert stats["pairs_removed"] >= 1
    assert inliers_of_bad() < 0.5 * before  # most of the wrong frame's matches are gone

    errors = ground_truth_errors(rec, load_truth_centres(rendered / "truth.json"),
                                 rendered / "limb.ply")
    assert errors["frames_compared"] == 20
    assert errors["centre_error_median_mm"] <= 0.3
    assert errors["centre_error_max_mm"] <= 1.5
    assert errors["scale_error_pct"] <= 0.05
    assert errors["limb_points"] > 200
    assert errors["limb_point_distance_median_mm"] <= 0.2


@pytest.mark.slow
def test_marker_pose_mapper_triangulates_from_the_marker_map(rendered: Path, tmp_path: Path
                                                            ) -> None:
    """sfm.mapper: marker-poses: no incremental mapping; the matches are triangulated from
    the marker-map poses (0.3 mm of made-up noise here) and the joint adjustment with the
    marker corners refines them to the accuracy of the incremental path."""
    scan = copy_scan(rendered, tmp_path)
    run_sfm(scan, config(mapper="marker-poses"))
    rep = report(scan)
    assert [a["strategy"] for a in rep["attempts"]] == ["marker-poses"]
    assert rep["strategy"] == "marker-poses" and rep["registered_fraction"] >= 0.95
    assert "map_incremental_s" not in rep["timings_s"]
    assert rep["marker_adjustment"]["corner_points"] >= 40
    rec = pycolmap.Reconstruction(scan.sfm_model_dir)
    errors = ground_truth_errors(rec, load_truth_centres(rendered / "truth.json"),
                                 rendered / "limb.ply")
    assert errors["centre_error_median_mm"] <= 0.3
    assert errors["centre_error_max_mm"] <= 1.5
    assert errors["scale_error_pct"] <= 0.05
    assert errors["limb_point_distance_median_mm"] <= 0.2


# --------------------------------------------------------------------------- retry and errors


@pytest.mark.slow
def test_bad_initial_pair_is_retried_from_the_best_pair(rendered: Path, tmp_path: Path) -> None:
    """Two frames on opposite sides of the limb cannot start a model; the retry can."""
    scan = copy_scan(rendered, tmp_path)
    run_sfm(scan, config(init_pair=["frame_000000.png", "frame_000050.png"]))
    rep = report(scan)
    assert rep["attempts"][0]["strategy"] == "incremental-forced-pair"
    assert rep["attempts"][0]["ok"] is False
    assert rep["strategy"] == "incremental-best-pair"
    assert rep["registered"] >= 19


@pytest.mark.slow
def test_too_few_registered_frames_is_a_one_line_error(rendered: Path, tmp_path: Path) -> None:
    """Frames whose masks are empty have no features and cannot register."""
    scan = copy_scan(rendered, tmp_path)
    for frame in scan.frame_paths()[:6]:
        cv2.imwrite(str(scan.mask_path(frame)), np.zeros((HEIGHT, WIDTH), np.uint8))
    with pytest.raises(StageError) as exc:
        run_sfm(scan, config(min_registered_fraction=0.9))
    line = exc.value.one_line()
    assert "\n" not in line
    assert "registered only 14/20 frames" in line
    assert "min_registered_fraction" in line and "fix:" in line
    assert not scan.final_stage_dir("sfm").exists()


@pytest.mark.slow
def test_alignment_residual_above_limit_fails_with_the_residual(rendered: Path,
                                                                tmp_path: Path) -> None:
    """Marker poses that belong to other frames (two scans mixed up) cannot be aligned."""
    scan = copy_scan(rendered, tmp_path)
    data = json.loads(scan.marker_cameras.read_text())
    names = sorted(data["frames"])
    order = np.random.default_rng(3).permutation(len(names))
    data["frames"] = {names[i]: data["frames"][names[j]] for i, j in enumerate(order)}
    scan.marker_cameras.write_text(json.dumps(data))
    with pytest.raises(StageError) as exc:
        run_sfm(scan, config())
    msg = exc.value.one_line()
    assert "alignment to the marker frame failed" in msg
    residual = float(msg.split("median camera-centre residual ")[1].split(" mm")[0])
    assert residual > 3.0
    assert "max_alignment_residual_mm = 3 mm" in msg


@pytest.mark.slow
def test_a_frame_far_from_its_marker_pose_is_dropped_and_cross_checked(rendered: Path,
                                                                       tmp_path: Path) -> None:
    """A frame whose marker pose disagrees by 60 mm is a misregistration: dropped from the
    incremental model, and the marker-pose strategy is tried as a cross-check."""
    scan = copy_scan(rendered, tmp_path)
    data = json.loads(scan.marker_cameras.read_text())
    bad = "frame_000070.png"
    R = np.asarray(data["frames"][bad]["R"])
    t = np.asarray(data["frames"][bad]["t"])
    data["frames"][bad]["t"] = (t - R @ np.array([60.0, 0.0, 0.0])).tolist()  # centre +60 mm x
    scan.marker_cameras.write_text(json.dumps(data))
    run_sfm(scan, config(refine="anchor"))
    rep = report(scan)
    assert rep["attempts"][0]["strategy"] == "incremental"
    assert rep["attempts"][0]["misregistered"] == [bad]
    assert [a["strategy"] for a in rep["attempts"]] == ["incremental", "marker-poses"]
    assert rep["registered"] >= 19
    assert rep["alignment"]["residual_max_mm"] < 10.0
    # the other frames are held at their marker-map poses; the wrong one is not
    rec = pycolmap.Reconstruction(scan.sfm_model_dir)
    poses = scan.load_marker_poses()
    assert rep["anchor"]["frames_fixed"] >= 18
    # its features do not reproject at the wrong marker pose: it is not held there
    assert bad not in rep["anchor"]["frames_explained_by_marker_pose"]
    for img in rec.images.values():
        if img.has_pose and img.name != bad:
            assert np.linalg.norm(img.projection_center() - poses[img.name].centre) < 1e-3
    if bad in {img.name for img in rec.images.values() if img.has_pose}:
        bad_img = next(img for img in rec.images.values() if img.name == bad)
        assert np.linalg.norm(bad_img.projection_center() - poses[bad].centre) > 30.0


def test_missing_mask_and_unknown_init_frame_fail_before_work(rendered: Path,
                                                               tmp_path: Path) -> None:
    scan = copy_scan(rendered, tmp_path)
    with pytest.raises(ConfigError, match=r"no frame named frame_999999\.png"):
        run_sfm(scan, config(init_pair=["frame_000000.png", "frame_999999.png"]))
    scan.mask_path(scan.frame_paths()[3]).unlink()
    with pytest.raises(StageError, match="1 frames have no mask"):
        run_sfm(scan, config())


# --------------------------------------------------------------------------- helpers


def test_pose_pairs_follow_view_overlap() -> None:
    cams = ring_cameras(n_per_ring=12, elevations_deg=(30.0,))
    poses = {f"f{i:02d}": MarkerPose(R, t) for i, (R, t) in enumerate(cams)}
    names = [*sorted(poses), "nopose"]
    pairs = pose_pairs(names, poses, neighbours=4, max_angle_deg=70.0)
    assert all(a < b for a, b in pairs) and len(set(pairs)) == len(pairs)
    ring_gap = {min(abs(int(a[1:]) - int(b[1:])), 12 - abs(int(a[1:]) - int(b[1:])))
                for a, b in pairs if "nopose" not in (a, b)}
    assert ring_gap == {1, 2}  # 30 and 60 degrees apart; opposite views never
    # the image without a pose is paired with its neighbours in frame order
    assert {p for p in pairs if "nopose" in p} == {("f10", "nopose"), ("f11", "nopose")}


def test_prepare_images_undistorts_frames_and_masks(tmp_path: Path) -> None:
    cam = CameraIntrinsics("OPENCV", 320, 240, 300.0, 300.0, 159.5, 119.5, k1=-0.25, k2=0.08)
    # a blob whose undistorted position is known
    point = np.array([[[0.3, -0.2, 1.0]]])
    dist_px = cv2.projectPoints(point, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].ravel()
    ideal_px = (cam.K @ point.ravel())[:2]
    img = np.zeros((240, 320), np.uint8)
    cv2.circle(img, (round(float(dist_px[0])), round(float(dist_px[1]))), 4, 255, -1)
    (tmp_path / "in").mkdir()
    cv2.imwrite(str(tmp_path / "in" / "frame_000000.png"), img)
    cv2.imwrite(str(tmp_path / "in" / "mask.png"), img)
    pinhole = prepare_images([tmp_path / "in" / "frame_000000.png"], [tmp_path / "in" / "mask.png"],
                             cam, tmp_path / "images", tmp_path / "masks")
    assert pinhole.model == "PINHOLE" and not pinhole.has_distortion
    und = np.asarray(cv2.imread(str(tmp_path / "images" / "frame_000000.png"),
                                cv2.IMREAD_GRAYSCALE))
    mask = np.asarray(cv2.imread(str(tmp_path / "masks" / "frame_000000.png"),
                                 cv2.IMREAD_GRAYSCALE))
    assert set(np.unique(mask)) <= {0, 255}
    ys, xs = np.nonzero(mask)
    assert np.hypot(xs.mean() - ideal_px[0], ys.mean() - ideal_px[1]) < 1.0
    m = cv2.moments(und.astype(np.float32))
    assert np.hypot(m["m10"] / m["m00"] - ideal_px[0], m["m01"] / m["m00"] - ideal_px[1]) < 1.0


def test_prepare_images_links_undistorted_frames(tmp_path: Path) -> None:
    (tmp_path / "in").mkdir()
    src = tmp_path / "in" / "frame_000003.png"
    cv2.imwrite(str(src), np.full((8, 8), 7, np.uint8))
    cam = CameraIntrinsics("PINHOLE", 8, 8, 10.0, 10.0, 3.5, 3.5)
    prepare_images([src], [src], cam, tmp_path / "images", tmp_path / "masks")
    assert (tmp_path / "images" / src.name).read_bytes() == src.read_bytes()


def test_blank_background_keeps_the_keypoints_inside_the_mask(tmp_path: Path) -> None:
    """Grey beyond the margin, the image untouched within it; COLMAP's SIFT on the blanked
    copy finds (almost) the same keypoints inside the mask."""
    rng = np.random.default_rng(3)
    texture = cv2.resize(rng.integers(0, 256, (60, 80), dtype=np.uint8), (640, 480),
                         interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(texture, (0, 0), 1.0)
    mask = np.zeros((480, 640), np.uint8)
    cv2.circle(mask, (320, 240), 120, 255, -1)
    for d in ("images", "masks"):
        (tmp_path / d).mkdir()
    name = "frame_000000.png"
    cv2.imwrite(str(tmp_path / "images" / name), img)
    cv2.imwrite(str(tmp_path / "masks" / name), mask)
    sift_images(tmp_path / "images", tmp_path / "masks", [name], tmp_path / "blank", 16, 0.0, 2)
    out = np.asarray(cv2.imread(str(tmp_path / "blank" / name), cv2.IMREAD_GRAYSCALE))
    r = np.hypot(*np.meshgrid(np.arange(640) - 320, np.arange(480) - 240))
    assert np.array_equal(out[r <= 135], img[r <= 135])
    assert (out[r >= 138] == 128).all()

    def keypoints(folder: str) -> np.ndarray:
        db = tmp_path / f"{folder}.db"
        masks = tmp_path / f"colmap_masks_{folder}"
        masks.mkdir()
        cv2.imwrite(str(masks / f"{name}.png"), mask)
        cam = CameraIntrinsics("PINHOLE", 640, 480, 500.0, 500.0, 319.5, 239.5)
        extract_features(db, tmp_path / folder, [name], masks, cam, 640, 8192, 1, first_octave=0)
        with pycolmap.Database.open(db) as database:
            return np.asarray(database.read_keypoints(1))[:, :2]

    full, blank = keypoints("images"), keypoints("blank")
    assert len(full) > 100
    assert abs(len(blank) - len(full)) <= 0.02 * len(full)
    d = np.linalg.norm(full[:, None] - blank[None], axis=-1).min(axis=1)
    assert np.mean(d < 0.05) > 0.95


def test_sift_clahe_finds_keypoints_on_dark_low_contrast_skin(tmp_path: Path) -> None:
    """A dark, low-contrast texture (grey levels 18-30, like the dark-skin phantom) gives
    SIFT few keypoints; through CLAHE (sfm.sift_clahe) it gives many more."""
    rng = np.random.default_rng(5)
    texture = cv2.resize(rng.random((60, 80)), (640, 480), interpolation=cv2.INTER_CUBIC)
    img = np.clip(18 + 12 * texture, 0, 255).astype(np.uint8)
    img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    mask = np.full((480, 640), 255, np.uint8)
    for d in ("images", "masks", "colmap_masks"):
        (tmp_path / d).mkdir()
    name = "frame_000000.png"
    cv2.imwrite(str(tmp_path / "images" / name), img)
    cv2.imwrite(str(tmp_path / "masks" / name), mask)
    cv2.imwrite(str(tmp_path / "colmap_masks" / f"{name}.png"), mask)
    sift_images(tmp_path / "images", tmp_path / "masks", [name], tmp_path / "clahe", -1, 2.0, 1)
    assert cv2.imread(str(tmp_path / "clahe" / name), cv2.IMREAD_UNCHANGED).ndim == 2
    cam = CameraIntrinsics("PINHOLE", 640, 480, 500.0, 500.0, 319.5, 239.5)

    def count(folder: str) -> int:
        db = tmp_path / f"{folder}.db"
        extract_features(db, tmp_path / folder, [name], tmp_path / "colmap_masks", cam, 640, 8192, 1)
        with pycolmap.Database.open(db) as database:
            return len(database.read_keypoints(1))

    plain, clahe = count("images"), count("clahe")
    assert clahe > 3 * max(plain, 10)


@pytest.mark.slow
def test_keypoint_refinement_brings_limb_points_to_the_surface(rendered: Path, tmp_path: Path
                                                               ) -> None:
    """Tracks re-measured by patch alignment triangulate closer to the true surface."""
    medians = {}
    for refine in (False, True):
        scan = copy_scan(rendered, tmp_path / str(refine))
        run_sfm(scan, config(refine_keypoints=refine))
        rec = pycolmap.Reconstruction(scan.sfm_model_dir)
        errors = ground_truth_errors(rec, load_truth_centres(rendered / "truth.json"),
                                     rendered / "limb.ply")
        medians[refine] = errors["limb_point_distance_median_mm"]
        rep = report(scan)["keypoint_refinement"]
        if refine:
            assert rep["refined"] >= 0.5 * rep["observations"] > 0
            assert 0.0 < rep["median_shift_px"] < 1.0
            assert rep["retriangulated"]
            assert rep["reprojection_px"]["after"] < rep["reprojection_px"]["before"]
            assert errors["centre_error_median_mm"] <= 0.3
        else:
            assert rep == {}
    assert medians[True] < 0.85 * medians[False], medians
