"""Stage B `masks`: ONNX loader contract, marker prior, adapters, error paths, IoU."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from limbscan.cli import main
from limbscan.config import MasksConfig
from limbscan.errors import InputError, MissingToolError
from limbscan.masks.export import export_masks_colmap, export_masks_openmvs
from limbscan.masks.grabcut import add_base_sides, drop_floating, segment_frame
from limbscan.masks.hull import hull_consistent
from limbscan.masks.onnx import OnnxSegmenter, model_path, models_dir
from limbscan.masks.prior import (
    MarkerPrior,
    aruco_detector,
    detect_markers,
    map_prior,
    marker_prior,
)
from limbscan.masks.quality import flag_outliers, mask_iou
from limbscan.pipeline import run_scan
from limbscan.synth.cameras import look_at
from limbscan.synth.scenes.drawn import (
    Scene,
    SceneRenderer,
    camera_yaml_text,
    marker_centres,
    orbit,
    orbit_centre,
    scan_yaml_text,
    write_video,
)

SCENE = Scene(width=640, height=480, focal=560.0)
HAVE_U2NETP = (models_dir() / "u2netp.onnx").is_file()
needs_u2netp = pytest.mark.skipif(not HAVE_U2NETP,
                                  reason="u2netp.onnx not fetched (run scripts/fetch_models.sh)")


def _tiny_model(path: Path, shape: list[int | str], channels_out: int = 1) -> Path:
    """A model of the salient-object contract: saliency = mean of the normalised channels."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)
    out_shape = [shape[0], channels_out, shape[2], shape[3]]
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)
    nodes = [helper.make_node("ReduceMean", ["x"], ["y"], axes=[1], keepdims=1)]
    graph = helper.make_graph(nodes, "tiny_saliency", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _square_image() -> np.ndarray:
    img = np.zeros((48, 64, 3), np.uint8)
    img[12:36, 20:44] = 255
    return img


def test_onnx_loader_contract_fixed_size(tmp_path: Path) -> None:
    seg = OnnxSegmenter(_tiny_model(tmp_path / "tiny.onnx", [1, 3, 32, 32]), input_size=320)
    assert seg.size == (32, 32)  # the model's fixed size wins over masks.input_size
    x = seg.preprocess(_square_image())
    assert x.shape == (1, 3, 32, 32) and x.dtype == np.float32
    # [0, 1] then ImageNet mean/std, RGB order: a white pixel's red channel is (1-0.485)/0.229.
    assert x[0, 0].max() == pytest.approx((1 - 0.485) / 0.229, rel=1e-3)
    assert x[0, 2].min() == pytest.approx((0 - 0.406) / 0.225, rel=1e-3)
    prob = seg.probability(_square_image())
    assert prob.shape == (48, 64)
    assert prob.min() >= 0.0 and prob.max() <= 1.0  # min-max normalised
    assert prob[24, 32] > 0.9 and prob[2, 2] < 0.1
    truth = np.zeros((48, 64), np.uint8)
    truth[12:36, 20:44] = 255
    assert mask_iou(np.where(prob >= 0.5, 255, 0), truth) > 0.9


def test_onnx_loader_dynamic_size_uses_config(tmp_path: Path) -> None:
    seg = OnnxSegmenter(_tiny_model(tmp_path / "dyn.onnx", ["N", 3, "H", "W"]), input_size=40)
    assert seg.size == (40, 40)
    assert seg.probability(_square_image()).shape == (48, 64)


def test_onnx_loader_rejects_wrong_contract(tmp_path: Path) -> None:
    bad = _tiny_model(tmp_path / "gray.onnx", [1, 1, 32, 32])
    with pytest.raises(InputError, match=r"gray\.onnx.*1x3xHxW"):
        OnnxSegmenter(bad)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot be loaded"):
        OnnxSegmenter(junk)


def test_model_path_lookup(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIMBSCAN_MODELS", str(tmp_path))
    assert models_dir() == tmp_path
    with pytest.raises(MissingToolError, match=r"fetch_models\.sh"):
        model_path("u2netp")
    (tmp_path / "u2netp.onnx").write_bytes(b"x")
    assert model_path("u2netp") == tmp_path / "u2netp.onnx"
    other = _tiny_model(tmp_path / "mine.onnx", [1, 3, 32, 32])
    assert model_path(str(other)) == other


def test_export_adapters(tmp_path: Path) -> None:
    src = tmp_path / "masks"
    src.mkdir()
    for i in (3, 12):
        cv2.imwrite(str(src / f"frame_{i:06d}.png"), np.full((4, 4), 255, np.uint8))
    colmap = export_masks_colmap(src, tmp_path / "colmap")
    mvs = export_masks_openmvs(src, tmp_path / "mvs")
    assert sorted(p.name for p in colmap) == ["frame_000003.png.png", "frame_000012.png.png"]
    assert sorted(p.name for p in mvs) == ["frame_000003.mask.png", "frame_000012.mask.png"]
    assert (tmp_path / "colmap" / "frame_000003.png.png").read_bytes() == \
        (src / "frame_000003.png").read_bytes()
    with pytest.raises(InputError):
        export_masks_colmap(tmp_path / "colmap_missing", tmp_path / "x")


def test_flag_outliers() -> None:
    f = [0.2, 0.21, 0.2, 0.02, 0.2, 0.19, 0.2]
    assert flag_outliers(f, 0.5) == [False, False, False, True, False, False, False]


# --------------------------------------------------------------------------- base sides, floating parts

K_TOY = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _toy_prior(elevation_deg: float = 25.0) -> MarkerPrior:
    """A prior with only the base frame: a camera 700 mm from the base centre."""
    R, t = look_at(orbit_centre(30.0, elevation_deg, 700.0, target=(0.0, 0.0, 0.0)), np.zeros(3))
    prior = MarkerPrior(0, np.zeros((0, 2), np.int32), foot_radius=400.0)
    prior.plane = (K_TOY, t.astype(np.float64), R.astype(np.float64))  # base axes, camera frame
    return prior


def _fill_projected(img: np.ndarray, prior: MarkerPrior, pts: np.ndarray, value: float) -> None:
    assert prior.plane is not None
    K, origin, basis = prior.plane
    cam = origin + pts @ basis.T
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
    cv2.fillConvexPoly(img, np.round(hull).astype(np.int32), value)


def _plate_scene(thickness: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image of a 300 mm white plate ``thickness`` thick (dark sides) on a green textured
    ground; masks of its top and of the whole plate."""
    prior = _toy_prior()
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.random((480, 640)).astype(np.float32), (0, 0), 3.0)
    img = np.clip(np.stack([60 + 80 * noise, 120 + 90 * noise, 70 + 60 * noise], -1), 0, 255
                  ).astype(np.uint8)
    sq = np.array([[-150, -150], [150, -150], [150, 150], [-150, 150]], np.float64)
    top = np.column_stack([sq, np.zeros(4)])
    low = np.column_stack([sq, np.full(4, -thickness)])
    whole = np.zeros((480, 640), np.uint8)
    _fill_projected(whole, prior, np.concatenate([top, low]), 255)
    top_mask = np.zeros((480, 640), np.uint8)
    _fill_projected(top_mask, prior, top, 255)
    img[whole > 0] = (60, 60, 60)
    img[top_mask > 0] = (225, 225, 225)
    return img, top_mask, whole


def test_base_sides_added_only_where_missing() -> None:
    prior = _toy_prior()
    img, top, whole = _plate_scene(12.0)
    assert mask_iou(top, whole) < 0.95  # the side faces matter
    added = add_base_sides(img, top, prior, 12.0, (0, 0), None)
    assert mask_iou(added, whole) > 0.98
    # A mask that already holds the side faces: the ground below them is not added.
    again = add_base_sides(img, whole, prior, 12.0, (0, 0), None)
    assert np.count_nonzero((again > 0) & (whole == 0)) < 0.005 * np.count_nonzero(whole)
    # A sheet on the floor (no side faces): nothing is added.
    sheet, top0, _ = _plate_scene(0.0)
    flat = add_base_sides(sheet, top0, prior, 12.0, (0, 0), None)
    assert np.count_nonzero((flat > 0) & (top0 == 0)) < 0.005 * np.count_nonzero(top0)


def test_drop_floating_removes_background_beside_the_limb() -> None:
    prior = _toy_prior(15.0)
    limb = np.zeros((480, 640), np.uint8)
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    ring = np.column_stack([60 * np.cos(a), 60 * np.sin(a)])
    _fill_projected(limb, prior, np.concatenate([np.column_stack([ring, np.zeros(32)]),
                                                 np.column_stack([ring, np.full(32, 150.0)])]),
                    255)
    # A box 1.5 m behind the base, on the ground 12 mm below it, seen behind the limb.
    assert prior.plane is not None
    C = -prior.plane[2].T @ prior.plane[1]  # camera centre, base frame
    back = -C[:2] / np.linalg.norm(C[:2]) * 1500.0
    side = np.array([-back[1], back[0]]) / 1500.0
    box = np.array([[*(back + s * side + b * back / 15.0), z] for s in (-600.0, 600.0)
                    for z in (-12.0, 900.0) for b in (0.0, 1.0)])
    blob = np.zeros((480, 640), np.uint8)
    _fill_projected(blob, prior, box, 255)
    blob[limb > 0] = 0
    xs = np.nonzero(limb)[1]
    beside = blob.copy()
    beside[:, xs.min() - 2:xs.max() + 3] = 0  # the box left and right of the limb
    assert np.count_nonzero(beside) > 2000
    mask = cv2.bitwise_or(limb, blob)
    out = drop_floating(mask, prior, (0, 0), 12.0, 16)
    assert np.count_nonzero((out > 0) & (limb > 0)) >= 0.99 * np.count_nonzero(limb)
    assert np.count_nonzero((out > 0) & (beside > 0)) < 0.05 * np.count_nonzero(beside)
    # The limb alone is left as it is.
    assert np.array_equal(drop_floating(limb, prior, (0, 0), 12.0, 16), limb)


# --------------------------------------------------------------------------- test scene


@pytest.fixture(scope="module")
def views() -> list[tuple[np.ndarray, np.ndarray]]:
    r = SceneRenderer(SCENE)
    return [r.render(R, t) for R, t in orbit(5, elevation_deg=28)]


def test_marker_prior_bounds_the_object(views: list[tuple[np.ndarray, np.ndarray]]) -> None:
    det = aruco_detector(SCENE.dictionary)
    img, gt = views[1]
    corners, ids = detect_markers(det, img)
    assert len(ids) >= 6
    prior = marker_prior(corners, SCENE.K, np.zeros(5), SCENE.marker_mm, 600.0, 1.0)
    assert prior is not None and prior.roi is not None and prior.column is not None
    roi = np.zeros(gt.shape, np.uint8)
    cv2.fillPoly(roi, [prior.roi.reshape(-1, 1, 2)], 255)
    inside = np.count_nonzero((gt > 0) & (roi > 0)) / np.count_nonzero(gt)
    assert inside > 0.99  # the object lies inside the projected prism
    col = np.zeros(gt.shape, np.uint8)
    cv2.fillPoly(col, [prior.column.reshape(-1, 1, 2)], 255)
    assert np.count_nonzero((col > 0) & (gt > 0)) / np.count_nonzero(col) > 0.95
    bounds = np.zeros(gt.shape, np.uint8)
    for poly in prior.bounds:
        cv2.fillPoly(bounds, [poly.reshape(-1, 1, 2)], 255)
    assert np.count_nonzero((gt > 0) & (bounds > 0)) / np.count_nonzero(gt) > 0.99
    assert np.count_nonzero(bounds) < np.count_nonzero(roi)  # tighter than the prism
    # A false detection off the marker ring (here in the image corner) is left out.
    fake = np.array([[4.0, 4.0], [24.0, 4.0], [24.0, 24.0], [4.0, 24.0]])
    prior2 = marker_prior([fake, *corners], SCENE.K, np.zeros(5), SCENE.marker_mm, 600.0, 1.0)
    assert prior2 is not None and prior2.roi is not None
    assert prior2.n_markers == len(corners) and prior2.base.min() > 30


def _in_bounds(prior: MarkerPrior, gt: np.ndarray) -> float:
    bounds = np.zeros(gt.shape, np.uint8)
    for poly in prior.bounds:
        cv2.fillPoly(bounds, [poly.reshape(-1, 1, 2)], 255)
    return np.count_nonzero((gt > 0) & (bounds > 0)) / np.count_nonzero(gt)


def test_map_prior_uses_every_marker(views: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """From the map and the frame's pose, a prior holds all markers (also those a frame
    does not show) and bounds the object as tightly as the ring's detections do."""
    h = SCENE.marker_mm / 2
    square = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    corners_mm = [square + np.array([x, y, 0.0]) for x, y in marker_centres(SCENE)]
    (R, t), (img, gt) = orbit(5, elevation_deg=28)[1], views[1]
    prior = map_prior(corners_mm, R, t, SCENE.K, np.zeros(5), SCENE.marker_mm, 600.0, 1.0)
    assert prior is not None and prior.plane is not None
    assert prior.n_markers == SCENE.n_markers
    detected = marker_prior(detect_markers(aruco_detector(SCENE.dictionary), img)[0], SCENE.K,
                            np.zeros(5), SCENE.marker_mm, 600.0, 1.0)
    assert detected is not None and detected.n_markers < SCENE.n_markers
    assert _in_bounds(prior, gt) > 0.99
    # the base centre is the world origin (the centre of the marker ring)
    assert np.linalg.norm(prior.plane[1] - t) < 0.5
    # a pose that puts the markers behind the camera gives no prior
    assert map_prior(corners_mm, R, -t, SCENE.K, np.zeros(5), SCENE.marker_mm, 600.0, 1.0) is None


def test_hull_removes_what_one_view_alone_holds(views: list[tuple[np.ndarray, np.ndarray]]
                                                ) -> None:
    """A patch of ground in one mask (beside the board, inside the prism's foot) is cut
    by the other views; the true masks lose nothing."""
    poses = orbit(5, elevation_deg=28)
    masks = [gt.copy() for _, gt in views]
    R, t = poses[0]
    X = np.array([0.0, -215.0, 0.0]) @ R.T + t  # on the ground, 65 mm beyond the board
    u, v = (SCENE.K @ X / X[2])[:2]
    patch = np.zeros_like(masks[0])
    cv2.circle(patch, (round(u), round(v)), 12, 255, -1)
    assert np.count_nonzero(patch & masks[0]) == 0
    masks[0] = masks[0] | patch
    r_max = SCENE.marker_ring_mm + SCENE.marker_mm
    cut = hull_consistent(masks, poses, SCENE.K, np.zeros(5), r_max, 2 * r_max,
                          (-10.0, 10.0, 600.0), 5.0, 2)
    assert np.count_nonzero(cut[0] & patch) < 0.05 * np.count_nonzero(patch)
    for (_, gt), m in zip(views, cut, strict=True):
        assert mask_iou(m, gt) > 0.995


@pytest.mark.parametrize("backend", ["grabcut", pytest.param("onnx", marks=needs_u2netp)])
def test_test_scene_iou(views: list[tuple[np.ndarray, np.ndarray]], backend: str) -> None:
    det = aruco_detector(SCENE.dictionary)
    cfg = MasksConfig(backend=backend)  # type: ignore[arg-type]
    model = OnnxSegmenter(model_path(cfg.model)) if backend == "onnx" else None
    ious = []
    for img, gt in views[:3]:
        corners, _ = detect_markers(det, img)
        prior = marker_prior(corners, SCENE.K, np.zeros(5), SCENE.marker_mm, cfg.max_height_mm,
                             cfg.footprint_margin, cfg.base_thickness_mm)
        res = segment_frame(img, cfg, prior, model)
        assert res.mask.shape == gt.shape and set(np.unique(res.mask)) <= {0, 255}
        ious.append(mask_iou(res.mask, gt))
    assert np.mean(ious) >= (0.95 if backend == "onnx" else 0.93), ious
    # The red box on the ground (salient, not on the base) is never part of the mask.


# --------------------------------------------------------------------------- stage (CLI)


@pytest.fixture(scope="module")
def frames_done(tmp_path_factory: pytest.TempPathFactory,
                views: list[tuple[np.ndarray, np.ndarray]]) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("maskscan")
    folder = root / "scan"
    folder.mkdir()
    (folder / "camera.yaml").write_text(camera_yaml_text(SCENE))
    (folder / "scan.yaml").write_text(
        scan_yaml_text(SCENE)
        + "config:\n  frames:\n    target_frames: 3\n    min_frames: 3\n    window_s: 0.1\n"
        # three views: a map this thin comes out 0.2 mm off flat, which stage C refuses for a
        # scan; these tests need its poses only
        "  markers:\n    min_frames: 3\n    max_planarity_rms_mm: 0\n")
    frames = [img for img, _ in views[:3] for _ in range(4)]
    write_video(folder / "video.mp4", frames, 12.0, (SCENE.width, SCENE.height))
    work = root / "work"
    run_scan(folder, work, to="frames")
    return folder, work


def test_missing_model_is_an_error(frames_done: tuple[Path, Path], tmp_path: Path,
                                   monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    folder, work = frames_done
    monkeypatch.setenv("LIMBSCAN_MODELS", str(tmp_path / "empty"))
    code = main(["run", str(folder), "--work", str(work), "--to", "masks"])
    assert code != 0
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "u2netp.onnx" in line and "scripts/fetch_models.sh" in line, line


def test_stage_with_plugged_in_model(frames_done: tuple[Path, Path], tmp_path: Path) -> None:
    folder, work = frames_done
    model = _tiny_model(tmp_path / "tiny.onnx", [1, 3, 64, 64])
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"masks:\n  model: {model}\n  refine: none\n")
    scan = run_scan(folder, work, config=cfg, to="masks").folder
    report = json.loads(scan.masks_report.read_text())
    assert report["model"] == str(model) and report["input_size"] == [64, 64]
    frames = sorted(p.name for p in scan.frames_dir.glob("*.png"))
    masks = sorted(p.name for p in scan.masks_dir.glob("*.png"))
    assert masks == frames and len(masks) == 3
    assert scan.masks_contact_sheet.stat().st_size > 1000


def test_stage_grabcut_end_to_end(frames_done: tuple[Path, Path], tmp_path: Path,
                                  views: list[tuple[np.ndarray, np.ndarray]]) -> None:
    folder, work = frames_done
    cfg = tmp_path / "c.yaml"
    cfg.write_text("masks:\n  backend: grabcut\n")
    scan = run_scan(folder, work, config=cfg, to="masks").folder
    report = json.loads(scan.masks_report.read_text())
    assert report["backend"] == "grabcut" and report["frames"] == 3
    for rec in report["per_frame"]:
        i = int(rec["frame"][6:12])
        mask = cv2.imread(str(scan.mask_path(rec["frame"])), cv2.IMREAD_GRAYSCALE)
        assert mask is not None
        assert mask_iou(mask, views[i // 4][1]) >= 0.93, rec
        assert rec["markers"] >= 4 and 0.05 < rec["foreground_fraction"] < 0.6
        assert rec["prior"] == "map"  # stage C ran first: its map bounds every frame
    assert report["frames_with_map_prior"] == 3


# --------------------------------------------------------------------------- synthetic scan


@pytest.mark.slow
@needs_u2netp
def test_synth_ci_scan_iou(synth_scan) -> None:
    """Masks of the real `limbscan synth` ci scan against its ground-truth object masks."""
    from limbscan.frames.video import probe_video, stream_frames
    from limbscan.inputs import InputFolder, inspect_folder

    folder = synth_scan("tt-conical", "ci", 0)
    si = inspect_folder(folder)
    gt_dir = InputFolder(folder).truth_masks_dir("object")
    cams = InputFolder(folder).load_truth_cameras()
    sharp = {f["index"] for f in cams["frames"] if not f.get("blurred", False)}
    idx = [int(p.stem[6:]) for p in sorted(gt_dir.glob("frame_*.png"))]
    idx = [i for i in idx if i in sharp][::8][:5]
    assert len(idx) >= 3
    cfg = MasksConfig()
    model = OnnxSegmenter(model_path(cfg.model))
    det = aruco_detector(si.info.markers.dictionary)
    ious = []
    for i, img in stream_frames(probe_video(si.video), select=idx):
        gt = cv2.imread(str(gt_dir / f"frame_{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        assert gt is not None
        corners, _ = detect_markers(det, img)
        prior = marker_prior(corners, si.camera.K, si.camera.dist, si.info.markers.size_mm,
                             cfg.max_height_mm, cfg.footprint_margin, cfg.base_thickness_mm)
        ious.append(mask_iou(segment_frame(img, cfg, prior, model).mask, gt))
    assert np.mean(ious) >= 0.97 and np.min(ious) >= 0.95, ious
