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
from limbscan.segmentation import (
    OnnxSegmenter,
    aruco_detector,
    detect_markers,
    marker_prior,
    mask_iou,
    model_path,
    models_dir,
    segment_frame,
)
from limbscan.stages.masks import export_masks_colmap, export_masks_openmvs, flag_outliers
from limbscan.testscene import Scene, SceneRenderer, camera_yaml_text, orbit, scan_yaml_text, write_video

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


@pytest.mark.parametrize("backend", ["grabcut", pytest.param("onnx", marks=needs_u2netp)])
def test_test_scene_iou(views: list[tuple[np.ndarray, np.ndarray]], backend: str) -> None:
    det = aruco_detector(SCENE.dictionary)
    cfg = MasksConfig(backend=backend)  # type: ignore[arg-type]
    model = OnnxSegmenter(model_path(cfg.model)) if backend == "onnx" else None
    ious = []
    for img, gt in views[:3]:
        corners, _ = detect_markers(det, img)
        prior = marker_prior(corners, SCENE.K, np.zeros(5), SCENE.marker_mm, cfg.max_height_mm,
                             cfg.footprint_margin)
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
        + "config:\n  frames:\n    target_frames: 3\n    min_frames: 3\n    window_s: 0.1\n")
    frames = [img for img, _ in views[:3] for _ in range(4)]
    write_video(folder / "video.mp4", frames, 12.0, (SCENE.width, SCENE.height))
    work = root / "work"
    assert main(["run", str(folder), "--work", str(work), "--to", "frames"]) == 0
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
    assert main(["run", str(folder), "--work", str(work), "--to", "masks", "--config",
                 str(cfg)]) == 0
    report = json.loads((work / "02_masks" / "report.json").read_text())
    assert report["model"] == str(model) and report["input_size"] == [64, 64]
    frames = sorted(p.name for p in (work / "01_frames" / "images").glob("*.png"))
    masks = sorted(p.name for p in (work / "02_masks" / "masks").glob("*.png"))
    assert masks == frames and len(masks) == 3
    assert (work / "02_masks" / "contact_sheet.jpg").stat().st_size > 1000


def test_stage_grabcut_end_to_end(frames_done: tuple[Path, Path], tmp_path: Path,
                                  views: list[tuple[np.ndarray, np.ndarray]]) -> None:
    folder, work = frames_done
    cfg = tmp_path / "c.yaml"
    cfg.write_text("masks:\n  backend: grabcut\n")
    assert main(["run", str(folder), "--work", str(work), "--to", "masks", "--config",
                 str(cfg)]) == 0
    report = json.loads((work / "02_masks" / "report.json").read_text())
    assert report["backend"] == "grabcut" and report["frames"] == 3
    for rec in report["per_frame"]:
        i = int(rec["frame"][6:12])
        mask = cv2.imread(str(work / "02_masks" / "masks" / rec["frame"]), cv2.IMREAD_GRAYSCALE)
        assert mask_iou(mask, views[i // 4][1]) >= 0.93, rec
        assert rec["markers"] >= 4 and 0.05 < rec["foreground_fraction"] < 0.6


# --------------------------------------------------------------------------- synthetic scan


@pytest.mark.slow
@needs_u2netp
def test_synth_ci_scan_iou(synth_scan) -> None:  # type: ignore[no-untyped-def]
    """Masks of the real `limbscan synth` ci scan against its ground-truth object masks."""
    from limbscan.inputs import inspect_folder
    from limbscan.video import probe_video, stream_frames

    folder = synth_scan("tt-conical", "ci", 0)
    si = inspect_folder(folder)
    gt_dir = folder / "ground_truth" / "masks" / "object"
    cams = json.loads((folder / "ground_truth" / "cameras.json").read_text())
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
        corners, _ = detect_markers(det, img)
        prior = marker_prior(corners, si.camera.K, si.camera.dist, si.info.markers.size_mm,
                             cfg.max_height_mm, cfg.footprint_margin)
        ious.append(mask_iou(segment_frame(img, cfg, prior, model).mask, gt))
    assert np.mean(ious) >= 0.97 and np.min(ious) >= 0.95, ious
