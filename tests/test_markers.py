"""Stage C `markers`: detection, poses, map, marker frame, the stage and its errors.

Test scans are rendered here: a square base carrying a ring of ArUco markers of known
size is seen by pinhole cameras of known pose (:func:`limbscan.targets.render_view`,
supersampled homography warps), optionally through lens distortion.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import norm

from limbscan.config import MarkersConfig, PipelineConfig
from limbscan.errors import ConfigError, StageError
from limbscan.fileio import read_json, write_json
from limbscan.inputs import CameraIntrinsics, MarkerSpec, ScanInfo, ScanInput
from limbscan.markers.detect import MarkerDetector, quad_problem
from limbscan.markers.dictionary import get_dictionary, square_points
from limbscan.markers.geometry import invert, pose_matrix, project, rms, tag_pose_candidates, undistort_points
from limbscan.markers.map import MarkerMap, _camera_from_map, marker_frame, tag_groups
from limbscan.markers.refine import _edge_offsets, refine_corners, remove_dilation
from limbscan.runner import Stage, run_pipeline
from limbscan.scanfolder import ScanFolder
from limbscan.synth.cameras import look_at
from limbscan.targets import marker_base, plane_texture, render_view

W, H = 640, 360
K = np.array([[560.0, 0.0, 319.5], [0.0, 560.0, 179.5], [0.0, 0.0, 1.0]])
SIZE = 20.0
RING_IDS = list(range(12))


def ring(ids: list[int], radius: float = 60.0, phase: float = 0.0) -> dict[int, tuple[float, float]]:
    ang = phase + np.arange(len(ids)) * 2 * np.pi / len(ids)
    return {i: (radius * float(np.cos(a)), radius * float(np.sin(a))) for i, a in zip(ids, ang, strict=True)}


def truth_corners(centres: dict[int, tuple[float, float]]) -> dict[int, np.ndarray]:
    return {i: square_points(SIZE) + np.array([x, y, 0.0]) for i, (x, y) in centres.items()}


def orbit(n: int, radius: float = 260.0, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cameras around the base at varying heights, looking at points near its centre."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n + rng.uniform(-0.1, 0.1)
        el = np.deg2rad(rng.uniform(30, 65))
        C = radius * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        poses.append(look_at(C, rng.uniform(-15, 15, 3) * np.array([1, 1, 0])))
    return poses


def distort(img: np.ndarray, Kd: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Image of a lens with ``dist`` from an ideal pinhole image with the same K."""
    h, w = img.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = undistort_points(pts, Kd, dist).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderValue=90)


def render_frames(centres: dict[int, tuple[float, float]], poses: list[tuple[np.ndarray, np.ndarray]],
                  dictionary: str = "DICT_4X4_50", dist: np.ndarray | None = None,
                  seed: int = 0) -> list[np.ndarray]:
    drawing = marker_base(dictionary, centres, SIZE, 180.0)
    tex, A = plane_texture(drawing, 8.0)
    rng = np.random.default_rng(seed)
    out = []
    for R, t in poses:
        img = render_view(tex, A, K, R, t, W, H).astype(np.float32)
        img = cv2.GaussianBlur(img, (0, 0), 0.5) + rng.normal(0, 1.0, img.shape)
        img = np.clip(img, 0, 255).astype(np.uint8)
        if dist is not None:
            img = distort(img, K, dist)
        out.append(img)
    return out


def make_scan(tmp: Path, images: list[np.ndarray], camera: CameraIntrinsics | None = None,
              spec: MarkerSpec | None = None) -> tuple[ScanFolder, ScanInput]:
    src = tmp / "scan"
    (src / "photos").mkdir(parents=True)
    for k, img in enumerate(images):
        cv2.imwrite(str(src / "photos" / f"img_{k:03d}.png"), img)
    cam = camera or CameraIntrinsics("PINHOLE", W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    (src / "camera.yaml").write_text("\n".join(f"{k}: {v}" for k, v in cam.to_yaml_dict().items()))
    scan_input = ScanInput(folder=src, kind="stills", media=tuple(sorted((src / "photos").iterdir())),
                           camera_yaml=src / "camera.yaml", camera=cam, scan_yaml=None,
                           info=ScanInfo(markers=spec or MarkerSpec()))
    return ScanFolder(src, tmp / "work"), scan_input


def copy_frames(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    """A minimal stand-in for stage A: the photos become frames, camera.yaml camera.json."""
    scan.frames_dir.mkdir(parents=True)
    for k, p in enumerate(scan_input.media):
        shutil.copy(p, scan.frame_path(k))
    write_json(scan.frames_camera, scan_input.camera.to_yaml_dict())
    return {"frames": len(scan_input.media)}


STAGES = (Stage("frames", copy_frames, ("frames",)),
          Stage("markers", "limbscan.stages.markers:map_markers", ("markers",)))


def run_markers(scan: ScanFolder, scan_input: ScanInput, **overrides: Any) -> None:
    config = PipelineConfig(markers=MarkersConfig(**overrides))
    run_pipeline(scan, config, scan_input, stages=STAGES)


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (no scale) R, t minimising |R src + t - dst|."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


# ---------------------------------------------------------------------------- unit tests
def test_unknown_dictionary_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="DICT_4X4_51"):
        get_dictionary("DICT_4X4_51")
    with pytest.raises(ConfigError, match="do not exist"):
        MarkerDetector("DICT_4X4_50", expected_ids=[3, 60])


def test_degenerate_quads_are_rejected() -> None:
    square = np.array([[0, 0], [30, 0], [30, 30], [0, 30]], float)
    assert quad_problem(square, 8, 0.2) == ""
    assert "small" in quad_problem(square / 10, 8, 0.2)
    assert "oblique" in quad_problem(square * np.array([1, 0.1]) * 5, 8, 0.2)
    bowtie = square[[0, 2, 1, 3]]
    assert quad_problem(bowtie, 8, 0.2) != ""


def test_detection_corners_are_subpixel_and_unexpected_ids_rejected() -> None:
    centres = ring(RING_IDS)
    poses = orbit(3, seed=3)
    images = render_frames(centres, poses)
    truth = truth_corners(centres)
    det = MarkerDetector("DICT_4X4_50", expected_ids=range(10))
    errs, plain_errs = [], []
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    plain = cv2.aruco.ArucoDetector(det.dictionary, params)
    for img, (R, t) in zip(images, poses, strict=True):
        res = det.detect(img)
        assert {r["id"] for r in res.rejected} <= {10, 11}
        assert set(res.tags) <= set(range(10)) and len(res.tags) >= 8
        T = pose_matrix(R, t)
        for i, c in res.tags.items():
            errs.append(c - project(K, T, truth[i]))
        corners, ids, _ = plain.detectMarkers(img)
        for c, i in zip(corners, ids.ravel(), strict=True):
            plain_errs.append(c.reshape(4, 2) - project(K, T, truth[int(i)]))
    # edge-line refinement removes the inward bias of OpenCV's corner refinement
    assert rms(np.array(errs)) < 0.08
    assert rms(np.array(errs)) < 0.5 * rms(np.array(plain_errs))


def test_ippe_returns_both_solutions_best_first() -> None:
    R, t = look_at(np.array([0.0, -150.0, 250.0]), np.zeros(3))
    T = pose_matrix(R, t)
    uv = project(K, T, square_points(SIZE))
    cands = tag_pose_candidates(uv, K, SIZE)
    assert len(cands) == 2
    assert cands[0][1] <= cands[1][1]
    assert np.allclose(cands[0][0], T, atol=1e-6)


def test_single_ambiguous_tag_is_not_registered() -> None:
    m = MarkerMap(SIZE, {0: np.eye(4), 1: pose_matrix(np.eye(3), [40.0, 0.0, 0.0])}, {})
    R, t = look_at(np.array([0.0, 0.0, 900.0]), np.zeros(3), up=(0.0, 1.0, 0.0))
    T = pose_matrix(R, t)
    frontal = {0: project(K, T, m.tag_corners(0))}  # far and frontal: the IPPE flip fits too
    assert _camera_from_map(frontal, m, K) is None
    both = {i: project(K, T, m.tag_corners(i)) for i in (0, 1)}
    T_est = _camera_from_map(both, m, K)
    assert T_est is not None and np.allclose(T_est, T, atol=1e-4)


def test_marker_frame_definition() -> None:
    centres = ring([4, 7, 9, 12, 20], radius=50.0, phase=0.3)
    rng = np.random.default_rng(5)
    G = pose_matrix(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-100, 100, 3))
    tags = {i: G @ pose_matrix(np.eye(3), [x + 5.0, y - 3.0, 0.0]) for i, (x, y) in centres.items()}
    R, t = look_at(np.array([0.0, 0.0, 300.0]), np.zeros(3))
    cams = {"a": pose_matrix(R, t) @ invert(G)}
    m = MarkerMap(SIZE, tags, cams)
    w = m.transformed(marker_frame(m))
    C = np.stack([w.tag_centre(i) for i in centres])
    assert np.allclose(C.mean(0), 0, atol=1e-9)
    assert np.allclose(C[:, 2], 0, atol=1e-9)
    lowest = w.tag_centre(4)
    assert lowest[0] > 0 and abs(lowest[1]) < 1e-9
    assert w.camera_centre("a")[2] > 0  # z toward the cameras
    # the camera sat 300 mm above the plane at (0, 0) of the unshifted ring
    assert w.camera_centre("a")[2] == pytest.approx(300.0, abs=1e-6)
    assert np.linalg.norm(w.camera_centre("a")[:2]) == pytest.approx(np.hypot(5.0, 3.0), abs=1e-6)
    # the lowest-id tag lies at radius 50 from the centroid of the (shifted) ring
    assert lowest[0] == pytest.approx(50.0, abs=1e-6)


def test_tag_groups() -> None:
    obs = {"a": {1: np.zeros((4, 2)), 2: np.zeros((4, 2))}, "b": {2: np.zeros((4, 2)), 3: np.zeros((4, 2))},
           "c": {7: np.zeros((4, 2)), 8: np.zeros((4, 2))}}
    assert tag_groups(obs) == [[1, 2, 3], [7, 8]]


# ---------------------------------------------------------------------------- the stage
def check_accuracy(scan: ScanFolder, centres: dict[int, tuple[float, float]],
                   poses: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    mp = read_json(scan.marker_map)
    cams = read_json(scan.marker_cameras)["frames"]
    truth = truth_corners(centres)
    ids = sorted(int(i) for i in mp["markers"])
    est = np.concatenate([np.array(mp["markers"][str(i)]["corners_mm"]) for i in ids])
    ref = np.concatenate([truth[i] for i in ids])
    R, t = kabsch(est, ref)
    aligned = est @ R.T + t
    corner_rms = float(np.sqrt(np.mean(np.sum((aligned - ref) ** 2, axis=1))))
    direct_rms = float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))
    sides = np.linalg.norm(est.reshape(-1, 4, 3) - np.roll(est.reshape(-1, 4, 3), -1, axis=1), axis=2)
    centre_err, rot_err = [], []
    for k, (Rg, tg) in enumerate(poses):
        name = f"frame_{k:06d}.png"
        if name not in cams:
            continue
        Re, te = np.array(cams[name]["R"]), np.array(cams[name]["t"])
        centre_err.append(np.linalg.norm(-Re.T @ te - (-Rg.T @ tg)))
        rot_err.append(np.rad2deg(Rotation.from_matrix(Re @ Rg.T).magnitude()))
    # the corner observations stage D adjusts with: the map's corners reproject onto them
    observed = read_json(scan.marker_observations)["frames"]
    assert set(observed) == set(cams)
    for name, tags in observed.items():
        Re, te = np.array(cams[name]["R"]), np.array(cams[name]["t"])
        for i, entry in tags.items():
            X = np.array(mp["markers"][i]["corners_mm"]) @ Re.T + te
            uv = X @ K.T
            err = np.linalg.norm(uv[:, :2] / uv[:, 2:] - np.array(entry["corners_px"]), axis=1)
            assert err.max() < 1.0 and entry["sigma_px"] >= 0.0
    return {"corner_rms": corner_rms, "direct_rms": direct_rms,
            "scale_err": abs(float(sides.mean()) / SIZE - 1),
            "centre_med": float(np.median(centre_err)), "rot_med": float(np.median(rot_err)),
            "n_cams": len(centre_err)}


def test_stage_recovers_map_and_cameras(tmp_path: Path) -> None:
    centres = ring(RING_IDS)
    poses = orbit(14, seed=1)
    scan, scan_input = make_scan(tmp_path, render_frames(centres, poses))
    run_markers(scan, scan_input)
    acc = check_accuracy(scan, centres, poses)
    assert acc["n_cams"] == 14
    assert acc["corner_rms"] <= 0.05
    assert acc["direct_rms"] <= 0.1  # the marker frame itself matches the truth's definition
    assert acc["centre_med"] <= 0.5
    assert acc["scale_err"] <= 0.0005
    assert acc["rot_med"] <= 0.1
    report = read_json(scan.markers_report)
    assert report["frames_used"] == 14 and report["tags_mapped"] == RING_IDS
    assert report["frame_rms_px"]["max"] < 1.0
    assert report["planarity_rms_mm"] < 0.05
    assert abs(report["scale_consistency"]["mean_error_percent"]) < 0.2
    assert scan.markers_plot.read_bytes()[:4] == b"\x89PNG"
    cams = read_json(scan.marker_cameras)["frames"]
    assert all(c["n_tags"] >= 3 for c in cams.values())


def test_stage_maps_tags_that_are_not_coplanar(tmp_path: Path) -> None:
    """Tags lifted by up to 4 mm and tilted by up to 6 degrees (a curled print, tags glued on
    an uneven base): by default the stage stops, the map is bent; with the planarity check
    off (``markers.max_planarity_rms_mm: 0``) every tag keeps its own pose, so the map
    follows them (corners within 0.05 mm after a rigid fit) and its planarity report says
    how far from flat they are."""
    rng = np.random.default_rng(7)
    centres = ring(RING_IDS)
    tag_poses = {}
    for i, (x, y) in centres.items():
        axis = np.array([*rng.normal(size=2), 0.0])
        axis *= np.deg2rad(rng.uniform(2.0, 6.0)) / np.linalg.norm(axis)
        R_i = Rotation.from_rotvec(axis).as_matrix()
        tag_poses[i] = (R_i, np.array([x, y, rng.uniform(0.0, 4.0)]))
    truth = {i: square_points(SIZE) @ R_i.T + t_i for i, (R_i, t_i) in tag_poses.items()}
    base_tex, base_A = plane_texture(marker_base("DICT_4X4_50", {}, SIZE, 180.0), 8.0)
    # each tag on its own 28 mm page (neighbours are 31 mm apart: the pages must not overlap)
    tags = {i: plane_texture(marker_base("DICT_4X4_50", {i: (0.0, 0.0)}, SIZE, 1.4 * SIZE), 8.0)
            for i in centres}
    poses = orbit(12, seed=3)
    images = []
    noise = np.random.default_rng(0)
    for R, t in poses:
        img = render_view(base_tex, base_A, K, R, t, W, H).astype(np.float32)
        for i, (tex, A) in tags.items():
            R_i, t_i = tag_poses[i]
            view = render_view(tex, A, K, R @ R_i, R @ t_i + t, W, H).astype(np.float32)
            cover = render_view(np.full_like(tex, 255), A, K, R @ R_i, R @ t_i + t, W, H, background=0)
            a = cover.astype(np.float32) / 255.0
            img = a * view + (1.0 - a) * img
        img = cv2.GaussianBlur(img, (0, 0), 0.5) + noise.normal(0, 1.0, img.shape)
        images.append(np.clip(img, 0, 255).astype(np.uint8))
    scan, scan_input = make_scan(tmp_path, images)
    with pytest.raises(StageError, match=r"marker map is bent: its corners lie 1\.\d\d mm RMS off"):
        run_markers(scan, scan_input)
    assert not scan.marker_map.exists()
    run_markers(scan, scan_input, max_planarity_rms_mm=0.0)
    mp = read_json(scan.marker_map)["markers"]
    ids = sorted(int(i) for i in mp)
    est = np.concatenate([np.array(mp[str(i)]["corners_mm"]) for i in ids])
    ref = np.concatenate([truth[i] for i in ids])
    R, t = kabsch(est, ref)
    corner_rms = float(np.sqrt(np.mean(np.sum((est @ R.T + t - ref) ** 2, axis=1))))
    # the truth's planarity as stage C defines it: corners about the plane of the tag centres
    c = ref.reshape(-1, 4, 3).mean(axis=1)
    normal = np.linalg.svd(c - c.mean(axis=0))[2][2]
    true_planarity = float(np.sqrt(np.mean(((ref - c.mean(axis=0)) @ normal) ** 2)))
    report = read_json(scan.markers_report)
    print(f"corners {corner_rms:.3f} mm, planarity {report['planarity_rms_mm']:.3f} mm "
          f"(truth {true_planarity:.3f} mm)")
    assert ids == RING_IDS and report["frames_used"] == 12
    assert corner_rms <= 0.05
    assert true_planarity > 0.8
    assert report["planarity_rms_mm"] == pytest.approx(true_planarity, abs=0.05)
    assert report["frame_rms_px"]["max"] < 1.0


@pytest.mark.parametrize("dist", [np.array([-0.12, 0.05, 0.001, -0.0005, 0.0]),
                                  np.array([-0.4, 0.15, 0.0, 0.0, 0.0])], ids=["mild", "k1=-0.4"])
def test_stage_undistorts_corners(tmp_path: Path, dist: np.ndarray) -> None:
    centres = ring(RING_IDS)
    poses = orbit(8, seed=2)
    cam = CameraIntrinsics("OPENCV", W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist)
    scan, scan_input = make_scan(tmp_path, render_frames(centres, poses, dist=dist), camera=cam)
    run_markers(scan, scan_input)
    acc = check_accuracy(scan, centres, poses)
    assert acc["n_cams"] == 8
    assert acc["corner_rms"] <= 0.08
    assert acc["scale_err"] <= 0.001
    assert read_json(scan.markers_report)["frame_rms_px"]["max"] < 1.0


def test_dilation_is_removed_in_the_recorded_image() -> None:
    """With distortion, the outline dilation (measured in the image as recorded) moves the
    sides there: undistorted, a 0.3 px shift near the edge of a k1 = -0.45 image is 0.87 px
    of side, not 0.63 px (barrel distortion squeezes the image's edges)."""
    from limbscan.markers.geometry import distort_points
    from limbscan.markers.refine import _edge_offsets

    Kd = np.array([[1550.0, 0, 1000], [0, 1550, 750], [0, 0, 1]])
    dist = np.array([-0.45, 0.2, 0.0, 0.0, 0.0])
    seen = np.array([[1700.0, 1200], [1760, 1200], [1760, 1260], [1700, 1260]])
    und = undistort_points(seen, Kd, dist)
    assert np.abs(distort_points(und, Kd, dist) - seen).max() < 1e-6
    expected = undistort_points(seen - 0.3 * _edge_offsets(seen[None])[0], Kd, dist)
    got = remove_dilation({7: und}, 0.3, (Kd, dist))[7]
    assert np.abs(got - expected).max() < 1e-6

    def side(c: np.ndarray) -> float:
        return float(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean())

    assert side(und) - side(got) == pytest.approx(0.874, abs=0.01)
    assert side(und) - side(remove_dilation({7: und}, 0.3)[7]) == pytest.approx(0.630, abs=0.01)


def test_other_dictionary_and_size_from_scan_yaml(tmp_path: Path) -> None:
    centres = {i + 3: c for i, c in ring(list(range(8)), radius=55.0).items()}
    poses = orbit(6, seed=4)
    drawing_size = SIZE  # rendered at 20 mm, declared 20 mm in a 6x6 dictionary
    images = render_frames(centres, poses, dictionary="DICT_6X6_250")
    scan, scan_input = make_scan(tmp_path, images, spec=MarkerSpec("DICT_6X6_250", drawing_size))
    run_markers(scan, scan_input, min_frames=4)
    acc = check_accuracy(scan, centres, poses)
    assert acc["corner_rms"] <= 0.08 and acc["scale_err"] <= 0.001


# ---------------------------------------------------------------------------- errors
def test_blurred_scan_warns_that_its_scale_is_uncertain(tmp_path: Path,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    """Markers of ~7 px cells under a 2.5 px lens blur (in linear light, then sRGB): the
    dilation cannot be measured reliably, the map comes out bent (corners ~3 mm off their
    plane) and the stage stops, saying to refocus. With the planarity check off, the freely
    re-triangulated sides spread by ~0.6 %; the stage says so (log and report). The same
    views unblurred give no warning."""
    from limbscan import srgb

    centres = ring(RING_IDS)
    sharp = render_frames(centres, orbit(10, seed=2))
    for name, images in (("sharp", sharp),
                         ("blurred", [srgb.to_srgb8(cv2.GaussianBlur(srgb.to_linear(i), (0, 0), 2.5))
                                      for i in sharp])):
        scan, scan_input = make_scan(tmp_path / name, images)
        caplog.clear()
        if name == "blurred":
            with pytest.raises(StageError, match="marker map is bent") as e:
                run_markers(scan, scan_input)
            assert "refocus on the base" in e.value.one_line()
            caplog.clear()
        run_markers(scan, scan_input, max_planarity_rms_mm=0.0 if name == "blurred" else 0.1)
        report = read_json(scan.markers_report)
        spread = report["scale_consistency"]["relative_spread_percent"]
        if name == "sharp":
            assert report["warnings"] == [] and spread < 0.05
            continue
        assert spread > 0.2
        assert "corners disagree" in report["warnings"][0] and "refocus" in report["warnings"][0]
        # frames above 1 px are warned about too (this map's worst frame fits to ~0.5 px)
        over = report["frame_rms_px"]["max"] > 1.0
        assert over == any("worse than 1.0 px" in w for w in report["warnings"])
        assert sum("corners disagree" in r.getMessage() for r in caplog.records) == 1


def test_error_no_markers_suggests_dictionary(tmp_path: Path) -> None:
    centres = ring(RING_IDS)
    images = render_frames(centres, orbit(5, seed=6), dictionary="DICT_5X5_50")
    scan, scan_input = make_scan(tmp_path, images)
    with pytest.raises(StageError, match="no DICT_4X4_50 markers found in any of the 5 frames") as e:
        run_markers(scan, scan_input)
    assert "DICT_5X5" in (e.value.hint or "")


def test_error_too_few_frames(tmp_path: Path) -> None:
    blank = np.full((H, W), 128, np.uint8)
    images = render_frames(ring(RING_IDS), orbit(2, seed=7)) + [blank] * 4
    scan, scan_input = make_scan(tmp_path, images)
    with pytest.raises(StageError, match="seen in only 2 of 6 frames, need at least 5") as e:
        run_markers(scan, scan_input)
    assert "min_frames" in (e.value.hint or "")


def test_error_map_does_not_connect(tmp_path: Path) -> None:
    a = render_frames(ring([0, 1, 2, 3, 4, 5]), orbit(3, seed=8))
    b = render_frames(ring([10, 11, 12, 13, 14, 15]), orbit(3, seed=9))
    scan, scan_input = make_scan(tmp_path, a + b)
    with pytest.raises(StageError, match=r"does not connect: tag groups \[0, 1, 2, 3, 4, 5\] and "
                                         r"\[10, 11, 12, 13, 14, 15\]"):
        run_markers(scan, scan_input, min_frames=3)


def test_error_intrinsics_size_mismatch(tmp_path: Path) -> None:
    images = render_frames(ring(RING_IDS), orbit(5, seed=10))
    cam = CameraIntrinsics("PINHOLE", 1280, 720, 1120.0, 1120.0, 639.5, 359.5)
    scan, scan_input = make_scan(tmp_path, images, camera=cam)
    with pytest.raises(StageError, match=r"are for 1280x720 but frame frame_000000\.png is 640x360"):
        run_markers(scan, scan_input)


def _blurred_marker(tag_id: int, cell_px: float, sigma_px: float, angle_deg: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A DICT_4X4_50 marker (with a one-cell white margin, on white) rendered 8x
    supersampled, box-filtered to pixels, blurred by a Gaussian in linear light and encoded
    with the sRGB curve, as a camera does; and its true outer corners (px)."""
    from limbscan import srgb

    ss, cells, size = 8, 6, 160
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    pattern = cv2.aruco.generateImageMarker(d, tag_id, cells, borderBits=1).astype(np.float32) / 255.0
    pattern = cv2.copyMakeBorder(pattern, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=1.0)
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    centre = np.array([size / 2 + 0.37, size / 2 - 0.21])
    # pattern cell (i, j) corner -> pixel: centre + R (cell - 4) * cell_px
    grid = np.array([[0, 0], [8, 0], [8, 8], [0, 8]], np.float64)
    dst = centre + (grid - 4.0) * cell_px @ R.T
    # (pattern pixel k spans k - 0.5 .. k + 0.5; output pixel p's centre is at p * ss + (ss - 1) / 2)
    H = cv2.getPerspectiveTransform((grid - 0.5).astype(np.float32),
                                    (dst * ss + (ss - 1) / 2).astype(np.float32))
    big = cv2.warpPerspective(pattern, H, (size * ss, size * ss), flags=cv2.INTER_NEAREST,
                              borderValue=1.0)
    lin = cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
    lin = cv2.GaussianBlur(lin, (0, 0), sigma_px)
    img = srgb.to_srgb8(lin)
    outer = centre + (np.array([[1, 1], [7, 1], [7, 7], [1, 7]], np.float64) - 4.0) * cell_px @ R.T
    return img, outer


@pytest.mark.parametrize("method", ["level", "centroid"])
def test_border_dilation_measures_the_tone_curve_shift(method: str) -> None:
    # blur sigma in linear light, then sRGB: the black square's 50 % grey level sits where
    # the linear edge profile is at 21.4 %, 0.79 sigma into the black
    sigma = 1.0
    expected = sigma * float(norm.ppf(0.2140))
    det = MarkerDetector("DICT_4X4_50", correct_dilation=True, inner_edge=method)
    found = []
    for tag_id, angle in [(3, 7.0), (11, 21.0), (23, -13.0)]:
        img, outer = _blurred_marker(tag_id, 9.0, sigma, angle)
        raw = MarkerDetector("DICT_4X4_50").detect(img).tags[tag_id]
        refined = refine_corners(img, raw, 6, black=det._cells(tag_id), inner_edge=method)
        assert refined is not None and refined[2] is not None
        delta = refined[2]
        corrected = remove_dilation({tag_id: refined[0]}, delta)[tag_id]
        # the uncorrected corners: the black square looks smaller by about 0.79 sigma a side
        shrink = float(np.mean(np.sum((raw - outer) * _edge_offsets(outer[None])[0], axis=1)) / 2)
        # (the pixel's own area adds to the blur)
        assert shrink == pytest.approx(expected, abs=0.1)
        found.append((delta, shrink, float(np.max(np.linalg.norm(corrected - outer, axis=1)))))
    dilation, shrink = np.median([f[0] for f in found]), np.median([f[1] for f in found])
    worst = max(f[2] for f in found)
    print(f"{method}: dilation {dilation:+.3f} px, true {shrink:+.3f} px, corners within {worst:.3f} px")
    assert dilation == pytest.approx(shrink, abs=0.1)
    if method == "level":  # both polarities located alike: the shift is measured, not guessed
        assert dilation == pytest.approx(shrink, abs=0.02)
        assert worst < 0.05


@pytest.mark.parametrize(("cell_px", "sigma_px"), [(9.0, 1.2), (12.0, 2.0), (16.0, 2.0)])
def test_blurred_markers_are_found_and_keep_their_size(cell_px: float, sigma_px: float) -> None:
    """Defocused or shaken markers (a Gaussian blur of 1.2-2 px, cells of 9-16 px): all
    are found, and with the outline dilation removed their size is within 0.25 % (0.03 %
    with cells 8 blurs wide, 0.2 % at 6; the tone curve alone makes them 3.3-4.4 % small).
    Before: the detector dropped a third of them (bits read too near the blurred cell
    edges), the corner refinement rejected the ones whose detected outline sat half a cell
    inside, and edge windows capped at 4 px left the 2 px blur 0.3-0.4 % small."""
    det = MarkerDetector("DICT_4X4_50", correct_dilation=True, dilation_per_tag=True)
    plain = MarkerDetector("DICT_4X4_50")
    errors, raw_errors = [], []
    for tag_id, angle in [(3, 7.0), (11, 21.0), (23, -13.0)]:
        img, outer = _blurred_marker(tag_id, cell_px, sigma_px, angle)
        other, _ = _blurred_marker(tag_id + 1, cell_px, sigma_px, -angle)
        image = np.hstack([img, other])
        found = det.detect(image)
        assert set(found.tags) == {tag_id, tag_id + 1}, found.rejected
        side = float(np.mean(np.linalg.norm(outer - np.roll(outer, -1, axis=0), axis=1)))
        o = _edge_offsets(outer[None])[0]
        for corners, out in ((found.tags[tag_id], errors), (plain.detect(image).tags[tag_id], raw_errors)):
            out.append(200.0 * float(np.sum((corners - outer) * o) / np.sum(o * o)) / side)
    print(f"cell {cell_px} px, blur {sigma_px} px: size {np.round(errors, 3)} % "
          f"(uncorrected {np.round(raw_errors, 2)} %)")
    assert max(raw_errors) < -2.0
    assert max(abs(e) for e in errors) < (0.05 if cell_px >= 8 * sigma_px else 0.25)


def test_common_level_locates_the_outline_as_well() -> None:
    """``common_level`` (one grey level per side for the outer and the border's inner
    edges) gives the same outline as the per-profile levels on cleanly blurred markers
    (measured: within 0.02 % of their size, 9 px cells under 1.2 px)."""
    det = MarkerDetector("DICT_4X4_50", correct_dilation=True, common_level=True)
    for tag_id, angle in [(3, 7.0), (11, 21.0)]:
        img, outer = _blurred_marker(tag_id, 9.0, 1.2, angle)
        other, _ = _blurred_marker(tag_id + 1, 9.0, 1.2, -angle)
        found = det.detect(np.hstack([img, other]))
        side = float(np.mean(np.linalg.norm(outer - np.roll(outer, -1, axis=0), axis=1)))
        o = _edge_offsets(outer[None])[0]
        size_error = 200.0 * float(np.sum((found.tags[tag_id] - outer) * o) / np.sum(o * o)) / side
        assert abs(size_error) < 0.05
        assert float(np.max(np.linalg.norm(found.tags[tag_id] - outer, axis=1))) < 0.05


def test_dilation_per_tag_follows_each_markers_own_blur() -> None:
    """Two markers in one image, one sharp and one blurred (a defocused or smaller one):
    the image's median dilation leaves both off by half the difference; each tag's own
    puts both where they are."""
    sharp, sharp_outer = _blurred_marker(3, 9.0, 0.5, 7.0)
    soft, soft_outer = _blurred_marker(23, 9.0, 1.2, -13.0)
    img = np.hstack([sharp, soft])
    truth = {3: sharp_outer, 23: soft_outer + np.array([sharp.shape[1], 0.0])}
    worst = {}
    for per_tag in (False, True):
        det = MarkerDetector("DICT_4X4_50", correct_dilation=True, dilation_per_tag=per_tag)
        result = det.detect(img)
        assert set(result.tags) == {3, 23} and result.dilation_px is not None
        worst[per_tag] = max(float(np.max(np.linalg.norm(result.tags[i] - truth[i], axis=1)))
                             for i in truth)
    print(f"corner error: image median {worst[False]:.3f} px, per tag {worst[True]:.3f} px")
    assert worst[False] > 0.2  # the two blurs differ by ~0.55 px of dilation
    assert worst[True] < 0.1
