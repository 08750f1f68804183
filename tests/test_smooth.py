"""Stage smooth and stage measure on real small meshes, through the runner.

The dense stage is replaced by a small real stage that writes a raw mesh the way
stage dense does (05_dense/mesh.ply: mm, marker frame, base plate included, a
floating fragment, a small hole); smooth and measure are the real stages.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from limbscan.config import PipelineConfig, SmoothConfig
from limbscan.errors import StageError
from limbscan.fileio import atomic_path, read_json
from limbscan.inputs import CameraIntrinsics, RoiSpec, ScanInfo, ScanInput
from limbscan.measure.figures import measure_mesh
from limbscan.meshio import load_mesh
from limbscan.runner import STAGES, Stage, run_pipeline
from limbscan.scanfolder import ScanFolder
from limbscan.smooth.mesh import smooth_limb

CAMERA = "model: PINHOLE\nwidth: 640\nheight: 480\nfx: 500.0\nfy: 500.0\ncx: 319.5\ncy: 239.5\n"


def revolved_limb(r0: float = 45.0, r1: float = 35.0, body: float = 120.0, n_phi: int = 96,
                  dz: float = 2.0) -> trimesh.Trimesh:
    """A closed truncated cone with a hemispherical-ish distal cap, from z = 0 up."""
    zs = np.arange(0.0, body + 1e-9, dz)
    rho = r0 + (r1 - r0) * zs / body
    th = np.linspace(0.0, math.pi / 2, 16)[1:-1]
    zs = np.concatenate([zs, body + r1 * np.sin(th)])
    rho = np.concatenate([rho, r1 * np.cos(th)])
    phi = np.linspace(0.0, 2 * math.pi, n_phi, endpoint=False)
    verts = np.stack([np.outer(rho, np.cos(phi)), np.outer(rho, np.sin(phi)),
                      np.repeat(zs[:, None], n_phi, 1)], -1).reshape(-1, 3)
    n = len(zs)
    verts = np.vstack([verts, [0, 0, 0], [0, 0, body + r1]])
    i = np.arange(n - 1)[:, None] * n_phi
    j = np.arange(n_phi)[None, :]
    jn = (j + 1) % n_phi
    side = np.concatenate([np.stack([i + j, i + jn, i + n_phi + jn], -1).reshape(-1, 3),
                           np.stack([i + j, i + n_phi + jn, i + n_phi + j], -1).reshape(-1, 3)])
    jj = np.arange(n_phi)
    bottom = np.stack([np.full(n_phi, n * n_phi), (jj + 1) % n_phi, jj], -1)
    top0 = (n - 1) * n_phi
    top = np.stack([top0 + jj, top0 + (jj + 1) % n_phi, np.full(n_phi, n * n_phi + 1)], -1)
    mesh = trimesh.Trimesh(verts, np.concatenate([side, bottom, top]), process=False)
    assert mesh.is_watertight and mesh.volume > 0
    return mesh


def raw_dense_mesh() -> trimesh.Trimesh:
    """Limb + base plate + floating fragment + a small hole, as a raw dense mesh."""
    limb = revolved_limb()
    centres = limb.triangles_center
    # remove a few faces on the side wall at z ~ 60 (phi ~ 0): a small hole
    r_at = 45.0 + (35.0 - 45.0) * 60.0 / 120.0
    hole = np.linalg.norm(centres - [r_at, 0.0, 60.0], axis=1) < 3.5
    assert 2 <= hole.sum() <= 20
    limb.update_faces(~hole)
    plate = trimesh.creation.box(extents=[200.0, 200.0, 4.0])
    plate.apply_translation([0.0, 0.0, -1.5])  # z from -3.5 to 0.5: below the margin
    fragment = trimesh.creation.icosphere(subdivisions=1, radius=3.0)
    fragment.apply_translation([80.0, 0.0, 40.0])
    out = trimesh.util.concatenate([limb, plate, fragment])
    assert isinstance(out, trimesh.Trimesh)
    return out


def test_smooth_limb_removes_base_fragments_and_closes(tmp_path: Path) -> None:
    raw = raw_dense_mesh()
    assert not raw.is_watertight
    unsmoothed = smooth_limb(raw, SmoothConfig(refine_edge_mm=None, iterations=0))
    res = smooth_limb(raw, SmoothConfig(refine_edge_mm=None, restore_radius_mm=None))
    for r in (unsmoothed, res):
        mesh = r.mesh
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.vertices[:, 2].min() >= 1.0 - 1e-9  # base plate gone
        assert np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1]).max() < 50.0  # fragment gone
        assert mesh.body_count == 1
        assert r.report["cap_faces"] > 0
    # cut, cap, hole patch and clean-up keep the solid above the cut (hole patch: < 0.2 %)
    cut_h = unsmoothed.report["above_base"]["cut_height_mm"]
    assert 1.0 <= cut_h < 2.0
    ref = measure_mesh(revolved_limb(), RoiSpec(height_mm=cut_h)).volume_ml
    assert unsmoothed.mesh.volume / 1000.0 == pytest.approx(ref, rel=2e-3)
    # the paper's 20 iterations shrink this coarse (3 mm edge) mesh: by 7 % here
    shrink = 1 - res.mesh.volume / unsmoothed.mesh.volume
    assert 0.02 < shrink < 0.10
    assert res.report["displacement_mm"]["max"] > 0.5
    # the rim left by the base cut did not move: it is capped flat at the cut height
    assert np.isclose(res.mesh.vertices[:, 2].min(), cut_h)


def test_refining_first_makes_the_shrinkage_negligible() -> None:
    """Laplacian shrinkage grows with the square of the edge length: splitting the
    edges first (midpoint subdivision, the surface does not move) cuts it ~4x per
    halving. A coarse small solid keeps the test fast; the figures on the phantoms at
    the default 0.5 mm are measured by scripts/bench_measure.py."""
    limb = revolved_limb(r0=22.0, r1=17.0, body=60.0, n_phi=48, dz=3.0)  # ~3 mm edges
    roi = RoiSpec(length_mm=60.0)
    before = measure_mesh(limb, roi, n_slices=6)
    heights = [s.height_mm for s in before.slices]
    coarse = smooth_limb(limb, SmoothConfig(refine_edge_mm=None, restore_radius_mm=None)).mesh
    fine = smooth_limb(limb, SmoothConfig(refine_edge_mm=0.75, restore_radius_mm=None)).mesh
    assert len(fine.faces) > 10 * len(coarse.faces)
    dv_coarse = 1 - measure_mesh(coarse, roi, 6).volume_ml / before.volume_ml
    dv_fine = 1 - measure_mesh(fine, roi, 6).volume_ml / before.volume_ml
    assert dv_coarse > 0.05  # 20 iterations on 3 mm edges at r ~ 20 mm: big shrinkage
    assert abs(dv_fine) < dv_coarse / 8
    from limbscan.measure.figures import slice_perimeters

    pc = slice_perimeters(coarse, heights)
    pf = slice_perimeters(fine, heights)
    for a, c, f in zip(before.slices, pc, pf, strict=True):
        assert abs(f.perimeter_mm / a.perimeter_mm - 1) < abs(c.perimeter_mm / a.perimeter_mm - 1) / 4


def test_restoration_undoes_the_shrinkage_but_keeps_the_noise_removed() -> None:
    """The default restore_radius_mm moves the vertices back by the low-pass of the
    smoothing's normal displacement: on a clean coarse solid the paper's 20 iterations
    then change volume and perimeters by far less than without it, and on a noisy copy
    the result is still closer to the clean surface than the noisy input."""
    limb = revolved_limb(r0=22.0, r1=17.0, body=60.0, n_phi=96, dz=1.5)
    roi = RoiSpec(length_mm=60.0)
    before = measure_mesh(limb, roi, n_slices=6)
    plain = smooth_limb(limb, SmoothConfig(restore_radius_mm=None)).mesh
    restored_res = smooth_limb(limb, SmoothConfig())
    restored = restored_res.mesh
    assert restored_res.report["restore"]["cg_converged"]
    dv_plain = abs(measure_mesh(plain, roi, 6).volume_ml / before.volume_ml - 1)
    after = measure_mesh(restored, roi, 6)
    dv = abs(after.volume_ml / before.volume_ml - 1)
    assert dv_plain > 0.01
    assert dv < dv_plain / 10
    # the slices of the cone away from the 5 degree kink where the cap starts (the
    # smoothing rounds the kink, and the low-passed restoration spreads that over a few
    # millimetres)
    for a, b in zip(before.slices, after.slices, strict=True):
        if a.height_mm < 45.0:
            assert abs(b.perimeter_mm / a.perimeter_mm - 1) < 1e-3
    # noise: +-0.3 mm along the normals, vertex by vertex
    rng = np.random.default_rng(0)
    noisy = limb.copy()
    inner = noisy.vertices[:, 2] > 1.0
    noisy.vertices[inner] += (rng.normal(0.0, 0.3, inner.sum())[:, None]
                              * limb.vertex_normals[inner])
    from trimesh.proximity import closest_point

    def deviation(mesh: trimesh.Trimesh) -> float:
        pts = mesh.vertices[(mesh.vertices[:, 2] > 5.0) & (mesh.vertices[:, 2] < 55.0)]
        _, dist, _ = closest_point(limb, pts)
        return float(np.sqrt(np.mean(dist ** 2)))

    smoothed = smooth_limb(noisy, SmoothConfig()).mesh
    assert deviation(smoothed) < 0.5 * deviation(noisy)


def test_distal_end_ignores_a_stray_tip_vertex() -> None:
    """The distal end is where the fitted section area reaches zero, not the highest
    vertex: a spike of one vertex at the tip does not move the ROI or its slices."""
    from limbscan.measure.roi import distal_height

    limb = revolved_limb(n_phi=96, dz=1.0)
    tip = int(np.argmax(limb.vertices[:, 2]))
    top = float(limb.vertices[tip, 2])
    assert distal_height(limb) == pytest.approx(top, abs=0.05)
    spiked = limb.copy()
    spiked.vertices[tip, 2] += 0.4
    assert distal_height(spiked) == pytest.approx(distal_height(limb), abs=0.05)
    roi = RoiSpec(length_mm=100.0)
    a, b = measure_mesh(limb, roi, 10), measure_mesh(spiked, roi, 10)
    assert b.cut_height_mm == pytest.approx(a.cut_height_mm, abs=0.05)
    # a plain cylinder top (flat end): the fit is ill-posed and the highest vertex is used
    flat = trimesh.creation.cylinder(radius=20.0, height=80.0, sections=64)
    flat.apply_translation([0.0, 0.0, 40.0])
    assert distal_height(flat) == pytest.approx(80.0)


def test_open_ragged_bottom_is_cut_flat_and_capped() -> None:
    """A dense mesh that stops short of the base (open, ragged rim up to z = 10)."""
    limb = revolved_limb()
    c = limb.triangles_center
    phi = np.arctan2(c[:, 1], c[:, 0])
    ragged = c[:, 2] < 6.0 + 4.0 * np.sin(3 * phi)  # rim between z = 2 and 10
    limb.update_faces(~ragged)
    limb.remove_unreferenced_vertices()
    # (an opening of fewer than max_hole_edges edges would be patched by the hole filler)
    res = smooth_limb(limb, SmoothConfig(refine_edge_mm=None, iterations=0, max_hole_edges=50))
    assert res.mesh.is_watertight
    rim_top = res.report["open_bottom_up_to_mm"]
    assert 9.0 < rim_top <= 12.0
    assert res.mesh.vertices[:, 2].min() > rim_top
    cut = res.report["above_base"]["cut_height_mm"]
    ref = measure_mesh(revolved_limb(), RoiSpec(height_mm=cut)).volume_ml
    assert res.mesh.volume / 1000.0 == pytest.approx(ref, rel=1e-9)


def test_smooth_fails_when_nothing_above_base() -> None:
    plate = trimesh.creation.box(extents=[100.0, 100.0, 2.0])
    with pytest.raises(StageError, match="no part of the mesh lies above the base margin"):
        smooth_limb(plate, SmoothConfig())


# ----------------------------------------------------------------------------- runner
def _scan_input(root: Path, roi: RoiSpec) -> ScanInput:
    folder = root / "scan"
    folder.mkdir()
    (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(64)))
    (folder / "camera.yaml").write_text(CAMERA)
    return ScanInput(folder=folder, kind="video", media=(folder / "video.mp4",),
                     camera_yaml=folder / "camera.yaml",
                     camera=CameraIntrinsics("PINHOLE", 640, 480, 500.0, 500.0, 319.5, 239.5),
                     scan_yaml=None, info=ScanInfo(limb="TT", roi=roi))


def _write_dense(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput
                 ) -> dict[str, Any]:
    with atomic_path(scan.dense_mesh) as tmp:
        raw_dense_mesh().export(tmp, file_type="ply")
    return {"faces": 1}


def _stages(upto: str = "measure") -> list[Stage]:
    """Earlier stages write nothing (the runner still gives them folders); dense writes
    the raw mesh; smooth and measure are the real stages."""
    out: list[Stage] = []
    for s in STAGES:
        if s.name in ("frames", "masks", "markers", "sfm"):
            out.append(Stage(s.name, lambda *_: {}, s.config_keys))
        elif s.name == "dense":
            out.append(Stage("dense", _write_dense, ("dense",)))
        else:
            out.append(s)
        if s.name == upto:
            break
    return out


def test_smooth_and_measure_stages_through_runner(tmp_path: Path) -> None:
    roi = RoiSpec(length_mm=100.0)
    scan_input = _scan_input(tmp_path, roi)
    scan = ScanFolder(scan_input.folder, tmp_path / "work")
    config = dataclasses.replace(PipelineConfig(), smooth=SmoothConfig(refine_edge_mm=1.5))
    outcomes = run_pipeline(scan, config, scan_input, stages=_stages())
    assert [o.status for o in outcomes] == ["ran"] * 7
    smoothed = load_mesh(scan.smooth_mesh)
    assert smoothed.is_watertight
    assert read_json(scan.smooth_report)["output"]["watertight"] is True

    doc = read_json(scan.measurements_json)
    assert doc["roi_length_mm"] == pytest.approx(100.0)
    assert len(doc["slices"]) == 10
    direct = measure_mesh(smoothed, roi, 10)
    assert doc["volume_ml"] == pytest.approx(direct.volume_ml, rel=1e-9)
    # the ROI of the smoothed limb is close to that of the clean solid (refined to
    # 1.5 mm edges only, to keep the test fast: the smoothing shrinks it by ~2 %)
    clean = measure_mesh(revolved_limb(), roi, 10)
    assert doc["volume_ml"] == pytest.approx(clean.volume_ml, rel=0.03)
    for a, b in zip(clean.slices[:8], doc["slices"][:8], strict=True):
        assert b["perimeter_mm"] == pytest.approx(a.perimeter_mm, rel=0.02)
    assert scan.measurements_csv.read_text().count("\n") == 11 + len(doc["levels"])
    assert scan.measure_plot.stat().st_size > 10_000
    assert read_json(scan.measure_report)["roi_mesh"]["watertight"] is True

    # published results: every mesh re-loads with trimesh to the same volume
    limb_vol = smoothed.volume
    for name in ("limb.ply", "limb.stl", "limb.obj"):
        back = trimesh.load(scan.result_file(name), force="mesh")
        assert isinstance(back, trimesh.Trimesh)
        assert back.is_watertight, name
        assert back.volume == pytest.approx(limb_vol, rel=1e-6), name
    for name in ("limb_roi.ply", "limb_roi.stl"):
        back = trimesh.load(scan.result_file(name), force="mesh")
        assert isinstance(back, trimesh.Trimesh)
        assert back.is_watertight, name
        assert back.volume / 1000.0 == pytest.approx(doc["volume_ml"], rel=1e-6), name
    assert read_json(scan.result_file("measurements.json"))["volume_ml"] == doc["volume_ml"]
    assert scan.result_file("measurements.csv").is_file()
    assert scan.result_file("limb.aop").read_text().startswith("AAOP1\n")

    # unchanged inputs: both stages are skipped on a second run
    again = run_pipeline(scan, config, scan_input, stages=_stages())
    assert [o.status for o in again][-2:] == ["skipped", "skipped"]


def test_measure_stage_roi_longer_than_limb_fails_one_line(tmp_path: Path) -> None:
    scan_input = _scan_input(tmp_path, RoiSpec(length_mm=400.0))
    scan = ScanFolder(scan_input.folder, tmp_path / "work")
    config = dataclasses.replace(PipelineConfig(), smooth=SmoothConfig(refine_edge_mm=None))
    with pytest.raises(StageError) as exc:
        run_pipeline(scan, config, scan_input, stages=_stages())
    line = exc.value.one_line()
    assert "stage 'measure'" in line and "longer than the limb" in line
    assert "\n" not in line
    assert not scan.measurements_json.exists()
