"""Known-answer and bad-input tests of ``limbscan compare`` (validation toolkit)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from limbscan.cli import main
from limbscan.errors import InputError
from limbscan.inputs import RoiSpec
from limbscan.validation.accuracy import CompareOptions, compare_meshes
from limbscan.validation.meshes import check_units

R = 50.0
CENTRE = np.array([0.0, 0.0, 60.0])


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    """A fine sphere (10k vertices) standing above the base plane z = 0."""
    m = trimesh.creation.icosphere(subdivisions=5, radius=R)
    m.apply_translation(CENTRE)
    return m


@pytest.fixture(scope="module")
def ischial() -> trimesh.Trimesh:
    """An asymmetric limb phantom (dented transfemoral), watertight, marker frame."""
    from limbscan.synth.phantoms import get_phantom

    return get_phantom("tf-ischial").mesh.copy()


def _scaled(mesh: trimesh.Trimesh, new_radius: float) -> trimesh.Trimesh:
    out = mesh.copy()
    out.vertices = CENTRE + (out.vertices - CENTRE) * (new_radius / R)
    return out


@pytest.mark.parametrize("roi", [RoiSpec(), RoiSpec(length_mm=R)])
def test_offset_sphere_gives_mre_and_analytic_volume_error(sphere: trimesh.Trimesh, roi: RoiSpec) -> None:
    delta = 0.2
    test = _scaled(sphere, R + delta)
    comp = compare_meshes(test, sphere, CompareOptions(align=False, roi=roi))
    f = comp.figures()
    assert f["mre_mm"] == pytest.approx(delta, abs=0.01)
    assert f["rmse_mm"] == pytest.approx(delta, abs=0.01)
    assert f["iqr_mm"] < 0.01
    assert f["hausdorff_mm"] == pytest.approx(delta, abs=0.01)
    assert f["mae_deg"] < 0.1
    # Whole sphere, or the half above the plane through the centre (length R from the
    # distal end): the scaling about the centre maps one ROI onto the other exactly.
    analytic = ((R + delta) ** 3 / R**3 - 1.0) * 100.0
    assert f["volume_error_pct"] == pytest.approx(analytic, rel=1e-4)
    assert f["volume_ref_ml"] > 0
    # Perimeters at the reference's slice heights: circle radii sqrt(r^2 - h^2).
    slices = comp.to_json()["slices"]
    assert len(slices) == 10
    for s in slices:
        h = s["height_mm"] - CENTRE[2]
        expected = (math.sqrt((R + delta) ** 2 - h**2) / math.sqrt(R**2 - h**2) - 1.0) * 100.0
        assert s["perimeter_error_pct"] == pytest.approx(expected, abs=0.05)
    by_key = {c["key"]: c["passed"] for c in comp.checks()}
    assert by_key["mre_mm"] is True and by_key["rmse_mm"] is True
    assert by_key["volume_error_pct"] is False  # 1.2 % > 1 %
    assert comp.passed is False


def test_inward_offset_is_negative(sphere: trimesh.Trimesh) -> None:
    f = compare_meshes(_scaled(sphere, R - 0.3), sphere, CompareOptions(align=False)).figures()
    assert f["mre_mm"] == pytest.approx(-0.3, abs=0.01)
    assert f["volume_error_pct"] < 0


def test_gaussian_noise_gives_rmse_sigma(sphere: trimesh.Trimesh) -> None:
    sigma = 0.3
    rng = np.random.default_rng(7)
    test = sphere.copy()
    test.vertices = sphere.vertices + sphere.vertex_normals * rng.normal(
        0.0, sigma, (len(sphere.vertices), 1)
    )
    f = compare_meshes(test, sphere, CompareOptions(align=False)).figures()
    assert f["rmse_mm"] == pytest.approx(sigma, rel=0.05)
    assert abs(f["mre_mm"]) < 0.02
    # IQR of a normal distribution = 1.349 sigma.
    assert f["iqr_mm"] == pytest.approx(1.349 * sigma, rel=0.08)
    assert f["mae_deg"] > 1.0


def test_local_bump_gives_hausdorff(sphere: trimesh.Trimesh) -> None:
    height, width = 1.5, 6.0
    test = sphere.copy()
    top = CENTRE + np.array([R, 0.0, 0.0])
    d = np.linalg.norm(sphere.vertices - top, axis=1)
    bump = height * np.exp(-0.5 * (d / width) ** 2)
    test.vertices = sphere.vertices + sphere.vertex_normals * bump[:, None]
    f = compare_meshes(test, sphere, CompareOptions(align=False)).figures()
    assert f["hausdorff_mm"] == pytest.approx(height, abs=0.03)
    assert f["hausdorff_mm"] > 1.0 and f["rmse_mm"] < 0.3


def test_rotated_translated_copy_is_realigned(ischial: trimesh.Trimesh) -> None:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=11).as_matrix()
    T[:3, 3] = [35.0, -60.0, 20.0]
    test = ischial.copy()
    test.apply_transform(T)
    comp = compare_meshes(test, ischial, CompareOptions(roi=RoiSpec(length_mm=150)))
    f = comp.figures()
    assert comp.registration.converged and comp.registration.fitness > 0.99
    assert f["rmse_mm"] < 0.01
    assert abs(f["volume_error_pct"]) < 0.01
    # The found transform undoes T.
    assert np.allclose(comp.registration.transform @ T, np.eye(4), atol=1e-3)
    assert comp.passed


def _write(mesh: trimesh.Trimesh, path: Path) -> Path:
    mesh.export(path)
    return path


def test_cli_json_and_html(
    tmp_path: Path, sphere: trimesh.Trimesh, capsys: pytest.CaptureFixture[str]
) -> None:
    ref = _write(sphere, tmp_path / "ref.ply")
    odd = tmp_path / "t<b>&'x\".ply"  # user strings must be escaped in the HTML
    _write(_scaled(sphere, R + 0.1), odd)
    out_json, out_html = tmp_path / "c.json", tmp_path / "c.html"
    code = main(
        [
            "compare",
            str(odd),
            str(ref),
            "--no-align",
            "--roi-length",
            "80",
            "--json",
            str(out_json),
            "--html",
            str(out_html),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "MRE" in printed and "PASS" in printed and "VErel" in printed
    data = json.loads(out_json.read_text())
    assert data["figures"]["mre_mm"] == pytest.approx(0.1, abs=0.01)
    assert {c["key"] for c in data["checks"]} >= {
        "mre_mm",
        "iqr_mm",
        "rmse_mm",
        "hausdorff_mm",
        "mae_deg",
        "volume_error_pct",
        "perimeter_error_pct",
    }
    assert all(isinstance(c["passed"], bool) for c in data["checks"])
    assert np.allclose(data["registration"]["transform"], np.eye(4))
    assert data["registration"]["fitness"] == 1.0 and "inlier_rmse_mm" in data["registration"]
    assert data["roi"]["cut_height_mm"] == pytest.approx(110.0 - 80.0, abs=0.01)
    assert len(data["slices"]) == 10
    page = out_html.read_text()
    assert "t&lt;b&gt;&amp;" in page and "t<b>" not in page
    assert page.count("data:image/png;base64,") == 2
    # --strict turns a failed threshold into exit status 1 (VErel 0.6 % passes, so use 0.5 mm).
    _write(_scaled(sphere, R + 0.5), tmp_path / "big.ply")
    assert main(["compare", str(tmp_path / "big.ply"), str(ref), "--no-align", "--strict"]) == 1


def test_units_mismatch_is_one_line_error(
    tmp_path: Path, sphere: trimesh.Trimesh, capsys: pytest.CaptureFixture[str]
) -> None:
    ref = _write(sphere, tmp_path / "ref.stl")
    metres = sphere.copy()
    metres.apply_scale(0.001)
    test = _write(metres, tmp_path / "metres.stl")
    assert main(["compare", str(test), str(ref)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "units mismatch" in err and "--test-scale 1000" in err
    # ... and the suggested fix works.
    assert main(["compare", str(test), str(ref), "--test-scale", "1000", "--no-align"]) == 0
    with pytest.raises(InputError, match="--ref-scale 1000"):
        check_units(sphere, metres, "A", "B")


@pytest.mark.parametrize("content", [b"", b"solid x\nthis is not an stl\n", b"\x00" * 84])
def test_empty_or_unreadable_mesh(
    tmp_path: Path, sphere: trimesh.Trimesh, content: bytes, capsys: pytest.CaptureFixture[str]
) -> None:
    ref = _write(sphere, tmp_path / "ref.stl")
    bad = tmp_path / "bad.stl"
    bad.write_bytes(content)
    assert main(["compare", str(bad), str(ref)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.stl" in err and "TEST" in err


def test_missing_file(tmp_path: Path, sphere: trimesh.Trimesh, capsys: pytest.CaptureFixture[str]) -> None:
    ref = _write(sphere, tmp_path / "ref.stl")
    assert main(["compare", str(ref), str(tmp_path / "nope.stl")]) == 2
    err = capsys.readouterr().err
    assert "REF" in err and "nope.stl" in err and "does not exist" in err


def test_alignment_failure_is_reported(tmp_path: Path, ischial: trimesh.Trimesh) -> None:
    """A test mesh of another shape: low ICP fitness -> explicit warning, FAIL."""
    box = trimesh.creation.box(extents=[60.0, 300.0, 60.0])
    box.apply_translation([0.0, 0.0, 150.0])
    comp = compare_meshes(box, ischial, CompareOptions(roi=RoiSpec(length_mm=150)))
    assert not comp.registration.converged
    assert any("did not converge" in w for w in comp.warnings)
    assert comp.passed is False
    data = comp.to_json()
    assert data["registration"]["converged"] is False and data["warnings"]


def test_help() -> None:
    for cmd in ("compare", "repeatability", "study"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0


def test_landmark_roi_equals_length_roi(sphere: trimesh.Trimesh) -> None:
    test = _scaled(sphere, R + 0.2)
    by_landmark = compare_meshes(
        test, sphere, CompareOptions(align=False, roi=RoiSpec(landmark_mm=(0, 0, 60)))
    )
    by_length = compare_meshes(test, sphere, CompareOptions(align=False, roi=RoiSpec(length_mm=R)))
    # the distal end is fitted on the icosphere's sections (within 0.02 mm of its top vertex)
    assert by_landmark.cut_height_mm == pytest.approx(by_length.cut_height_mm, abs=0.02)
    assert by_landmark.figures()["volume_error_pct"] == pytest.approx(
        by_length.figures()["volume_error_pct"], abs=1e-3)
    # Only the upper half is in the ROI.
    assert by_landmark.figures()["n_reference_points"] < 0.55 * len(sphere.vertices)


def test_open_reference_warns_and_still_measures_surface(sphere: trimesh.Trimesh) -> None:
    """A reference with a hole and no ROI: no volume (explicit warning), surface metrics still."""
    ref = sphere.copy()
    ref.update_faces(ref.triangles_center[:, 2] > 20.0)
    ref.remove_unreferenced_vertices()
    comp = compare_meshes(_scaled(sphere, R + 0.2), ref, CompareOptions(align=False))
    assert any("not measurable" in w for w in comp.warnings)
    f = comp.figures()
    assert f["volume_error_pct"] is None
    assert f["mre_mm"] == pytest.approx(0.2, abs=0.01)
    assert {c["key"]: c["passed"] for c in comp.checks()}["volume_error_pct"] is None
    json.dumps(comp.to_json(), allow_nan=False)


def test_partial_test_mesh_aligns_and_warns(ischial: trimesh.Trimesh) -> None:
    """A test mesh covering only the distal 100 mm: alignment holds (reverse overlap),
    the unmatched part of a 200 mm ROI is reported."""
    test = ischial.copy()
    test.update_faces(test.triangles_center[:, 2] > test.vertices[:, 2].max() - 100.0)
    test.remove_unreferenced_vertices()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    test.apply_transform(T)
    comp = compare_meshes(test, ischial, CompareOptions(roi=RoiSpec(length_mm=200)))
    assert comp.registration.converged
    assert comp.figures()["rmse_mm"] < 0.01
    assert any("found the test surface" in w for w in comp.warnings)
    assert any("not measurable" in w for w in comp.warnings)  # open test mesh: no volume


def test_reference_with_hole_inside_roi(sphere: trimesh.Trimesh) -> None:
    """A hole in the reference's ROI: surface metrics with the same cut, no VErel, a warning."""
    ref = sphere.copy()
    direction = np.array([1.0, 0.0, 0.4]) / np.linalg.norm([1.0, 0.0, 0.4])
    side = np.linalg.norm(ref.triangles_center - (CENTRE + R * direction), axis=1) < 6.0
    ref.update_faces(~side)
    ref.remove_unreferenced_vertices()
    comp = compare_meshes(
        _scaled(sphere, R + 0.2), ref, CompareOptions(align=False, roi=RoiSpec(length_mm=60))
    )
    assert comp.cut_height_mm == pytest.approx(110.0 - 60.0, abs=1e-6)
    assert comp.figures()["volume_error_pct"] is None
    assert comp.figures()["mre_mm"] == pytest.approx(0.2, abs=0.01)
    assert any("not measurable" in w for w in comp.warnings)


def test_roi_longer_than_reference_is_an_error(sphere: trimesh.Trimesh) -> None:
    with pytest.raises(InputError, match=r"REF: .*longer than the limb"):
        compare_meshes(sphere.copy(), sphere, CompareOptions(align=False, roi=RoiSpec(length_mm=500)))


def test_deviation_map_shows_where_a_bump_is(sphere: trimesh.Trimesh, tmp_path: Path) -> None:
    """``compare --deviation OUT.ply``: the test mesh coloured by its signed deviation, the
    value kept per vertex; a 1.5 mm bump comes out red at the bump, white elsewhere."""
    test = sphere.copy()
    top = CENTRE + np.array([R, 0.0, 0.0])
    d = np.linalg.norm(sphere.vertices - top, axis=1)
    test.vertices = sphere.vertices + sphere.vertex_normals * (1.5 * np.exp(-0.5 * (d / 6.0) ** 2))[:, None]
    test.export(tmp_path / "test.ply")
    sphere.export(tmp_path / "ref.ply")
    out = tmp_path / "deviation.ply"
    assert main(["compare", str(tmp_path / "test.ply"), str(tmp_path / "ref.ply"), "--no-align",
                 "--deviation", str(out)]) == 0
    dev = trimesh.load(out, process=False)
    values = np.asarray(dev.metadata["_ply_raw"]["vertex"]["data"]["deviation_mm"])
    assert len(values) == len(test.vertices)
    k = int(np.nanargmax(values))
    assert np.linalg.norm(dev.vertices[k] - top) < 3.0 and values[k] == pytest.approx(1.5, abs=0.05)
    colours = np.asarray(dev.visual.vertex_colors)[:, :3].astype(int)
    assert colours[k, 0] > colours[k, 2] + 60  # red at the bump
    far = d > 30.0
    assert np.all(np.abs(colours[far, 0] - colours[far, 2]) < 25)  # near white-grey: no deviation
    assert main(["compare", str(tmp_path / "test.ply"), str(tmp_path / "ref.ply"), "--no-align",
                 "--deviation", str(tmp_path / "d.stl")]) != 0
