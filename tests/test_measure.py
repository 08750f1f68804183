"""Measurement: ROI cut and cap, volume, axial slices, exports and `limbscan measure` errors.

Known answers: finely tessellated solids (prisms and frusta over regular n-gons) whose
polygonal figures are exact, and the analytic figures of the circles/ellipses they
approximate (within 0.05 %); the parametric phantoms of ``limbscan.synth``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import integrate

from limbscan.cli import main
from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.measure.figures import Measurements, measure_mesh, slice_heights, slice_perimeters
from limbscan.measure.frame import limb_frame
from limbscan.measure.levels import measure_named_levels
from limbscan.measure.roi import cut_roi, cut_roi_axial
from limbscan.meshio import load_mesh

N = 512  # polygon sides: circle vs polygon perimeter differs by 6e-6, area by 2.5e-5


def cylinder(r: float = 50.0, h: float = 200.0, n: int = N) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=n)
    m.apply_translation([0.0, 0.0, h / 2.0])
    return m


def poly_perimeter(r: float, n: int = N) -> float:
    return 2 * n * r * math.sin(math.pi / n)


def poly_area(r: float, n: int = N) -> float:
    return 0.5 * n * r * r * math.sin(2 * math.pi / n)


def concat(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    out = trimesh.util.concatenate(meshes)
    assert isinstance(out, trimesh.Trimesh)
    return out


def reload(path: Path) -> trimesh.Trimesh:
    out = trimesh.load(path, force="mesh")
    assert isinstance(out, trimesh.Trimesh)
    return out


def rel(a: float, b: float) -> float:
    return abs(a / b - 1.0)


# ----------------------------------------------------------------------------- known solids
def test_cylinder_roi_length_exact_and_analytic() -> None:
    r, h, L = 50.0, 200.0, 150.0
    m = measure_mesh(cylinder(r, h), RoiSpec(length_mm=L), n_slices=10)
    assert m.roi_length_mm == pytest.approx(L, abs=1e-6)
    assert m.cut_height_mm == pytest.approx(h - L, abs=1e-6)
    # exact against the polygon prism, within 0.05 % of the circular cylinder
    assert rel(m.volume_ml * 1000, poly_area(r) * L) < 1e-9
    assert rel(m.volume_ml * 1000, math.pi * r * r * L) < 5e-4
    # surface: side + distal disc, the cut cap excluded
    assert rel(m.surface_area_cm2 * 100, poly_perimeter(r) * L + poly_area(r)) < 1e-9
    assert rel(m.cap_area_cm2 * 100, poly_area(r)) < 1e-9
    assert len(m.slices) == 10
    for s in m.slices:
        assert rel(s.perimeter_mm, poly_perimeter(r)) < 1e-9
        assert rel(s.perimeter_mm, 2 * math.pi * r) < 5e-4
        assert rel(s.area_mm2, poly_area(r)) < 1e-9
        assert s.width_ml_mm == pytest.approx(2 * r, rel=1e-9)
        assert s.width_ap_mm == pytest.approx(2 * r, rel=1e-9)


def test_slices_at_interval_centres_never_at_ends() -> None:
    m = measure_mesh(cylinder(), RoiSpec(length_mm=100.0), n_slices=10)
    heights = [s.height_mm for s in m.slices]
    assert heights == pytest.approx([100.0 + 5.0 + 10.0 * i for i in range(10)])
    assert min(heights) > m.cut_height_mm and max(heights) < m.distal_height_mm
    assert slice_heights(0.0, 30.0, 3) == pytest.approx([5.0, 15.0, 25.0])


def test_cone_frustum_by_height_and_landmark() -> None:
    R, H, cut = 60.0, 300.0, 100.0
    cone = trimesh.creation.cone(radius=R, height=H, sections=N)  # apex at z = H
    m = measure_mesh(cone, RoiSpec(height_mm=cut), n_slices=10)
    r_cut = R * (1 - cut / H)
    exact = poly_area(r_cut) * (H - cut) / 3.0
    assert rel(m.volume_ml * 1000, exact) < 1e-9
    assert rel(m.volume_ml * 1000, math.pi * r_cut**2 * (H - cut) / 3.0) < 5e-4
    for s in m.slices:
        r = R * (1 - s.height_mm / H)
        assert rel(s.perimeter_mm, poly_perimeter(r)) < 1e-9
        assert rel(s.perimeter_mm, 2 * math.pi * r) < 5e-4
    # a landmark on the surface at the same height gives the same ROI
    lm = measure_mesh(cone, RoiSpec(landmark_mm=(r_cut, 0.0, cut)), n_slices=10)
    assert lm.volume_ml == pytest.approx(m.volume_ml, rel=1e-12)


def test_cut_through_vertex_ring_is_exact() -> None:
    # the trimesh cylinder has vertices exactly at z = 0 and z = h: a cut there and slices
    # through vertex rings must not break the cap
    c = cylinder(30.0, 100.0, 256)
    m = measure_mesh(c, RoiSpec(length_mm=100.0), n_slices=4)
    assert rel(m.volume_ml * 1000, poly_area(30.0, 256) * 100.0) < 1e-9
    sl = slice_perimeters(c, [0.0 + 1e-12, 50.0, 100.0 - 1e-12])
    assert all(rel(s.perimeter_mm, poly_perimeter(30.0, 256)) < 1e-6 for s in sl)


def test_annulus_and_two_legs_sections() -> None:
    outer = cylinder(50.0, 120.0)
    inner = cylinder(30.0, 120.0)
    inner.invert()
    tube = concat([outer, inner])
    m = measure_mesh(tube, RoiSpec(length_mm=100.0), n_slices=5)
    ring = poly_area(50.0) - poly_area(30.0)
    assert rel(m.volume_ml * 1000, ring * 100.0) < 1e-9
    for s in m.slices:
        assert rel(s.area_mm2, ring) < 1e-9
        assert rel(s.perimeter_mm, poly_perimeter(50.0) + poly_perimeter(30.0)) < 1e-9
    a = cylinder(20.0, 100.0)
    b = cylinder(20.0, 100.0)
    b.apply_translation([60.0, 0.0, 0.0])
    legs = concat([a, b])
    m2 = measure_mesh(legs, RoiSpec(height_mm=10.0), n_slices=3)
    assert rel(m2.volume_ml * 1000, 2 * poly_area(20.0) * 90.0) < 1e-9
    assert m2.slices[0].width_ml_mm == pytest.approx(100.0, rel=1e-9)
    assert cut_roi(legs, RoiSpec(height_mm=10.0)).is_watertight


def test_principal_axis_matches_base_normal_on_rotated_mesh() -> None:
    base = trimesh.creation.cone(radius=50.0, height=250.0, sections=N)
    ref = measure_mesh(base, RoiSpec(length_mm=180.0), n_slices=6)
    rot = trimesh.transformations.rotation_matrix(1.1, [0.3, -0.5, 0.8], point=[5, 6, 7])
    moved = base.copy()
    moved.apply_transform(rot)
    got = measure_mesh(moved, RoiSpec(length_mm=180.0), n_slices=6, axis="principal")
    assert rel(got.volume_ml, ref.volume_ml) < 1e-6
    # principal heights are from the proximal end (the cone's base, the wider end)
    assert got.distal_height_mm == pytest.approx(250.0, rel=1e-6)
    for a, b in zip(ref.slices, got.slices, strict=True):
        assert b.height_mm == pytest.approx(a.height_mm, abs=1e-6)
        assert rel(b.perimeter_mm, a.perimeter_mm) < 1e-6
    T = limb_frame(moved, "principal")
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # the ROI comes back in the input's coordinates, watertight
    roi = cut_roi(moved, RoiSpec(length_mm=180.0), axis="principal")
    assert roi.is_watertight
    assert rel(roi.volume, got.volume_ml * 1000) < 1e-9
    assert moved.contains(roi.vertices[:50] * 0.999 + roi.vertices.mean(0) * 0.001).all()


def test_frame_argument_shares_heights_between_meshes() -> None:
    a = cylinder(50.0, 200.0)
    b = cylinder(51.0, 200.0)
    T = limb_frame(a, "base-normal")
    sa = slice_perimeters(a, [50.0, 150.0], frame=T)
    sb = slice_perimeters(b, [50.0, 150.0], frame=T)
    assert [s.height_mm for s in sa] == [s.height_mm for s in sb]
    assert sb[0].perimeter_mm / sa[0].perimeter_mm == pytest.approx(51.0 / 50.0, rel=1e-9)


# ----------------------------------------------------------------------------- phantoms
def _phantoms() -> list[str]:
    try:
        from limbscan.synth.phantoms import PARAMETRIC
    except ImportError:
        return []
    return list(PARAMETRIC)


def _analytic_perimeter(shape: object, z: float) -> float:
    s = shape  # limbscan.synth.phantoms.ParametricShape
    if z <= s.body_mm:  # type: ignore[attr-defined]
        rho = float(s.rho(np.array(z)))  # type: ignore[attr-defined]
    else:
        a, c, th0 = s.cap_ellipse()  # type: ignore[attr-defined]
        z0 = s.body_mm - c * math.sin(th0)  # type: ignore[attr-defined]
        rho = a * math.cos(math.asin((z - z0) / c))
    dent = s.dent  # type: ignore[attr-defined]
    sx, sy = s.scale_x, s.scale_y  # type: ignore[attr-defined]

    def r(phi: float) -> float:
        f = 1.0 if dent is None else 1.0 - dent.depth * float(dent.b(np.array(z))) * \
            float(dent.w(np.array(phi)))
        return rho * f

    def speed(phi: float, d: float = 1e-6) -> float:
        x1, y1 = r(phi - d) * math.cos(phi - d) * sx, r(phi - d) * math.sin(phi - d) * sy
        x2, y2 = r(phi + d) * math.cos(phi + d) * sx, r(phi + d) * math.sin(phi + d) * sy
        return math.hypot(x2 - x1, y2 - y1) / (2 * d)

    val, _ = integrate.quad(speed, 0.0, 2 * math.pi, limit=400, epsrel=1e-10)
    return float(val)


@pytest.mark.parametrize("name", _phantoms())
def test_parametric_phantoms_against_analytic(name: str, tmp_path: Path) -> None:
    from limbscan.synth.phantoms import SHAPES, get_phantom

    ph = get_phantom(name)
    path = tmp_path / "limb.ply"  # as ground_truth/limb.ply
    ph.mesh.export(path)
    mesh = load_mesh(path)
    whole = measure_mesh(mesh, RoiSpec(), n_slices=10)
    assert ph.analytic_volume_mm3 is not None
    assert rel(whole.volume_ml * 1000, ph.analytic_volume_mm3) < 5e-4
    roi = measure_mesh(mesh, RoiSpec(length_mm=0.8 * ph.height_mm), n_slices=10)
    shape = SHAPES[name]
    for s in roi.slices:
        assert rel(s.perimeter_mm, _analytic_perimeter(shape, s.height_mm)) < 5e-4, s
    if shape.dent is None:
        def area(z: float) -> float:
            a, c, th0 = shape.cap_ellipse()
            z0 = shape.body_mm - c * math.sin(th0)
            rho = float(shape.rho(np.array(z))) if z <= shape.body_mm else \
                a * math.cos(math.asin(min(1.0, (z - z0) / c)))
            return math.pi * rho * rho * shape.scale_x * shape.scale_y

        cut = roi.cut_height_mm
        v1, _ = integrate.quad(area, cut, shape.body_mm, epsrel=1e-11)
        v2, _ = integrate.quad(area, shape.body_mm, shape.height_mm, epsrel=1e-11, limit=200)
        assert rel(roi.volume_ml * 1000, v1 + v2) < 5e-4


def test_real_open_scan_principal_axis() -> None:
    path = Path("/work/shared/data/limbs/tt_scan_ampscan.stl")
    if not path.is_file():
        pytest.skip("shared limb scan not present")
    mesh = load_mesh(path)
    assert not mesh.is_watertight  # open at the proximal cut
    m = measure_mesh(mesh, RoiSpec(length_mm=200.0), n_slices=10, axis="principal")
    assert m.roi_length_mm == pytest.approx(200.0)
    assert 500.0 < m.volume_ml < 2500.0
    perims = [s.perimeter_mm for s in m.slices]
    assert perims[-1] < perims[0]  # the distal end is the narrow, closed end
    assert cut_roi(mesh, RoiSpec(length_mm=200.0), axis="principal").is_watertight
    with pytest.raises(InputError, match="not watertight"):
        measure_mesh(mesh, RoiSpec(), axis="principal")


# ----------------------------------------------------------------------------- json / exports
def test_json_keys_and_round_trip() -> None:
    m = measure_mesh(cylinder(), RoiSpec(length_mm=120.0), n_slices=4)
    doc = json.loads(json.dumps(m.to_json()))
    for key in ("volume_ml", "surface_area_cm2", "roi_length_mm", "slices"):
        assert key in doc
    assert set(doc["slices"][0]) == {"height_mm", "perimeter_mm", "area_mm2", "width_ml_mm",
                                     "width_ap_mm"}
    back = Measurements.from_json(doc)
    assert back.volume_ml == m.volume_ml and back.slices == m.slices
    assert m.to_csv().count("\n") == 5
    # with the named levels (limbscan.measure.levels): in the JSON and as CSV rows
    figs = measure_named_levels(cylinder(), RoiSpec(length_mm=120.0), np.eye(4),
                                m.distal_height_mm, m.cut_height_mm)
    m2 = dataclasses.replace(m, levels=figs)
    back2 = Measurements.from_json(json.loads(json.dumps(m2.to_json())))
    assert back2.levels == figs and figs.shape_class == "cylindrical"
    assert m2.to_csv().count("\n") == 5 + len(figs.levels) == 5 + 3


@pytest.mark.parametrize("suffix", ["stl", "ply", "obj"])
def test_exports_reload_to_same_volume(suffix: str, tmp_path: Path) -> None:
    roi = cut_roi_axial(cylinder(), RoiSpec(length_mm=150.0)).mesh
    path = tmp_path / f"roi.{suffix}"
    roi.export(path)
    back = reload(path)
    assert back.is_watertight
    assert rel(back.volume, roi.volume) < 1e-6  # STL stores float32


# ----------------------------------------------------------------------------- CLI and errors
def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["measure", *args])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, err: str, pattern: str) -> None:
    assert code != 0
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("limbscan: error:")]
    assert len(lines) == 1, err
    assert pattern in lines[0], lines[0]
    assert "Traceback" not in err


def test_cli_table_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "limb.stl"
    cylinder().export(src)
    out_json = tmp_path / "m.json"
    roi_mesh = tmp_path / "roi.obj"
    code, out, _ = _cli([str(src), "--roi-length", "150", "--slices", "5", "--json",
                         str(out_json), "--roi-mesh", str(roi_mesh)], capsys)
    assert code == 0
    assert "perimeter" in out and "314.1" in out
    doc = json.loads(out_json.read_text())
    assert len(doc["slices"]) == 5
    assert rel(doc["volume_ml"] * 1000, poly_area(50.0) * 150.0) < 1e-6
    assert rel(reload(roi_mesh).volume, doc["volume_ml"] * 1000) < 1e-6


def test_cli_mesh_with_holes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    coarse = cylinder(50.0, 200.0, 64)
    v, f = trimesh.remesh.subdivide_to_size(coarse.vertices, coarse.faces, max_edge=8.0)
    c = trimesh.Trimesh(v, f)
    assert c.is_watertight
    # punch holes into the side wall above the cut
    centres = c.triangles_center
    keep = ~((centres[:, 2] > 120) & (centres[:, 2] < 130) & (centres[:, 0] > 45))
    c.update_faces(keep)
    src = tmp_path / "holes.ply"
    c.export(src)
    code, _, err = _cli([str(src), "--roi-length", "150"], capsys)
    _one_line_error(code, err, "not watertight")
    # a hole that reaches the cut plane
    code, _, err = _cli([str(src), "--roi-height", "125"], capsys)
    _one_line_error(code, err, "hole")


def test_cli_nothing_above_cut(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "limb.stl"
    cylinder().export(src)
    code, _, err = _cli([str(src), "--roi-height", "500"], capsys)
    _one_line_error(code, err, "no part of the mesh lies above the cut plane")
    below = cylinder()
    below.apply_translation([0.0, 0.0, -300.0])
    src2 = tmp_path / "below.stl"
    below.export(src2)
    code, _, err = _cli([str(src2)], capsys)
    _one_line_error(code, err, "no part of the mesh lies above the cut plane")


def test_cli_roi_longer_than_limb(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "limb.obj"
    cylinder().export(src)
    code, _, err = _cli([str(src), "--roi-length", "250"], capsys)
    _one_line_error(code, err, "longer than the limb")


def test_cli_unreadable_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid x\nfacet normal 0 0 1\n outer loop\n vertex 1 2\nendsolid\n")
    code, _, err = _cli([str(bad)], capsys)
    _one_line_error(code, err, str(bad))
    code, _, err = _cli([str(tmp_path / "missing.ply")], capsys)
    _one_line_error(code, err, "does not exist")
    txt = tmp_path / "mesh.txt"
    txt.write_text("hello")
    code, _, err = _cli([str(txt)], capsys)
    _one_line_error(code, err, "unsupported mesh format")
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    code, _, err = _cli([str(empty)], capsys)
    _one_line_error(code, err, str(empty))


def test_cli_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["measure", "--help"])
    assert exc.value.code == 0
    assert "--roi-length" in capsys.readouterr().out
