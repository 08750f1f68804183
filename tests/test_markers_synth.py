"""Stage `markers` end to end on a `limbscan synth` scan, against its ground truth.

The frames are decoded from the scan's video at ground-truth indices (every 5th,
about 40 frames, like the ci preset's frame selection) and the real stage runs on
them; the figures are the issue's targets.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from limbscan.config import MarkersConfig, PipelineConfig, load_preset
from limbscan.fileio import read_json, write_json
from limbscan.inputs import InputFolder, ScanInput, inspect_folder
from limbscan.runner import STAGES, Stage, run_pipeline
from limbscan.scanfolder import ScanFolder


@pytest.mark.slow
def test_markers_on_synth_scan(synth_scan: Callable[..., Path], tmp_path: Path) -> None:
    folder = synth_scan("tt-conical", "ci", 0)
    truth_m = InputFolder(folder).load_truth_markers()
    truth_c = {f["index"]: f for f in InputFolder(folder).load_truth_cameras()["frames"]}
    wanted = {i for i in truth_c if i % 5 == 0}
    images: dict[int, np.ndarray] = {}
    with av.open(str(folder / "video.mp4")) as c:
        for k, frame in enumerate(c.decode(c.streams.video[0])):
            if k in wanted:
                images[k] = frame.to_ndarray(format="bgr24")
    scan_input: ScanInput = inspect_folder(folder)

    def frames(scan: ScanFolder, config: PipelineConfig, si: ScanInput) -> dict[str, Any]:
        scan.frames_dir.mkdir(parents=True)
        for i, img in images.items():
            cv2.imwrite(str(scan.frame_path(i)), img)
        write_json(scan.frames_camera, si.camera.to_yaml_dict())
        return {}

    scan = ScanFolder(folder, tmp_path / "work")
    # the scan's preset (scan.yaml: ci), as `limbscan run` would use
    run_pipeline(scan, load_preset("ci"), scan_input,
                 stages=(Stage("frames", frames, ("frames",)),
                         Stage("markers", "limbscan.stages.markers:map_markers", ("markers",))))
    mp = read_json(scan.marker_map)
    assert mp["size_mm"] == truth_m["size_mm"]
    ids = sorted(mp["markers"], key=int)
    assert ids == sorted(truth_m["markers"], key=int)
    # rigid (no scale) alignment, and the similarity scale
    assert _corner_rms(mp, truth_m) <= 0.05
    aligned, centred_ref = _rigid_fit(mp, truth_m)
    scale = np.sum(aligned * centred_ref) / np.sum(aligned ** 2)
    assert abs(scale - 1) <= 0.0005
    cams = read_json(scan.marker_cameras)["frames"]
    assert len(cams) >= 0.8 * len(images)
    centre, rot = [], []
    for name, cam in cams.items():
        g = truth_c[int(name[6:12])]
        Re, te, Rg, tg = (np.array(cam["R"]), np.array(cam["t"]), np.array(g["R"]), np.array(g["t"]))
        centre.append(np.linalg.norm(-Re.T @ te + Rg.T @ tg))
        rot.append(np.rad2deg(Rotation.from_matrix(Re @ Rg.T).magnitude()))
        assert cam["rms_px"] < 1.0
    assert np.median(centre) <= 0.5
    assert np.median(rot) <= 0.1
    # the frames are rendered like a camera (blur in linear light, then the sRGB curve):
    # the outline dilation was measured and removed; without it the markers look smaller
    # than they are and the map comes out too large
    report = read_json(scan.markers_report)
    assert report["outline_dilation"]["frames_measured"] >= 0.5 * len(images)
    assert report["outline_dilation"]["median_px"] < -0.1
    plain = ScanFolder(folder, tmp_path / "plain")
    run_pipeline(plain, PipelineConfig(markers=MarkersConfig(correct_dilation=False)), scan_input,
                 stages=(Stage("frames", frames, ("frames",)),
                         Stage("markers", "limbscan.stages.markers:map_markers", ("markers",))))
    aligned0, centred_ref0 = _rigid_fit(read_json(plain.marker_map), truth_m)
    scale0 = np.sqrt(np.sum(centred_ref0 ** 2) / np.sum(aligned0 ** 2))
    assert 1 - scale0 > 0.005  # uncorrected: more than 0.5 % too large (measured: 2 %)


def _rigid_fit(map_json: dict[str, Any], truth: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The mapped corners rigidly (no scale) aligned to the true ones, both centred."""
    ids = sorted(map_json["markers"], key=int)
    est = np.concatenate([np.array(map_json["markers"][i]["corners_mm"]) for i in ids])
    ref = np.concatenate([np.array(truth["markers"][i]) for i in ids])
    ec, rc = est - est.mean(0), ref - ref.mean(0)
    U, _, Vt = np.linalg.svd(ec.T @ rc)
    R = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    return ec @ R.T, rc


def _corner_rms(map_json: dict[str, Any], truth: dict[str, Any]) -> float:
    aligned, ref = _rigid_fit(map_json, truth)
    return float(np.sqrt(np.mean(np.sum((aligned - ref) ** 2, axis=1))))


@pytest.mark.slow
def test_marker_frames_sharpen_the_map(synth_scan: Callable[..., Path], tmp_path: Path) -> None:
    """Stages A and C as the ci preset runs them: the further sharp frames stage A writes
    for the marker map (frames.marker_frames) join its optimisation but not its outputs."""
    import dataclasses

    folder = synth_scan("tt-conical", "ci", 0)
    truth = InputFolder(folder).load_truth_markers()
    scan_input = inspect_folder(folder)
    ci = load_preset("ci")
    assert ci.frames.marker_frames > 0
    rms = {}
    for label, n in (("with", ci.frames.marker_frames), ("without", 0)):
        config = dataclasses.replace(ci, frames=dataclasses.replace(ci.frames, marker_frames=n))
        scan = ScanFolder(folder, tmp_path / label)
        run_pipeline(scan, config, scan_input, to_stage="markers",
                     stages=tuple(s for s in STAGES if s.name in ("frames", "markers")))
        rms[label] = _corner_rms(read_json(scan.marker_map), truth)
        report = read_json(scan.markers_report)
        selected = {p.name for p in scan.frame_paths()}
        assert set(read_json(scan.marker_cameras)["frames"]) <= selected
        assert set(read_json(scan.marker_observations)["frames"]) <= selected
        assert set(report["frames_rejected"]) <= selected
        if n:
            extra = scan.marker_frame_paths()
            assert len(extra) > len(selected) and not {p.name for p in extra} & selected
            assert report["marker_frames"]["used"] >= 0.9 * len(extra)
        else:
            assert report["marker_frames"] == {"found": 0, "used": 0}
    # measured (tt-conical ci seed 0): 0.073 mm without, 0.047 mm with 93 more frames
    assert rms["with"] <= 0.05 and rms["with"] < 0.8 * rms["without"], rms
