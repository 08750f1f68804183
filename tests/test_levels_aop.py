"""Named levels, residual limb length, shape class and the AOP export/reader.

Known answers: finely tessellated solids of revolution (and an elliptic cylinder) whose
sections are known in closed form; the AOP reader is checked against hand-written files
of the layout in :mod:`limbscan.measure.aop` and against malformed ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh

from limbscan.config import MeasureConfig, PipelineConfig, from_dict
from limbscan.errors import ConfigError, InputError
from limbscan.inputs import CameraIntrinsics, RoiSpec, ScanInfo, ScanInput
from limbscan.measure.aop import format_aop, read_aop, regular_spokes, sample_aop, write_aop
from limbscan.measure.figures import Measurements
from limbscan.measure.levels import (
    LevelMeasurement,
    level_heights,
    measure_levels,
    measure_named_levels,
    perimeter_profile,
    shape_class,
)
from limbscan.measure.sections import _clip_above
from limbscan.scanfolder import ScanFolder
from limbscan.stages.measure import measure

N = 512  # polygon sides: radius error r (1 - cos(pi / N)) = 0.001 mm at r = 50


def revolved(radius: Callable[[np.ndarray], np.ndarray], length: float, ds: float = 0.5,
             n_phi: int = N, centre: tuple[float, float] = (0.0, 0.0)) -> trimesh.Trimesh:
    """Closed solid of revolution about a vertical axis through ``centre``: the base
    (proximal, flat) at z = 0, the distal end at z = length; ``radius(s)`` at a distance
    s from the distal end (0 at s = 0 closes the tip on the axis)."""
    s = np.arange(0.0, length + 1e-9, ds)
    r = radius(s)
    tip = r[0] <= 1e-12
    s, r = (s[1:], r[1:]) if tip else (s, r)
    z = length - s
    phi = np.linspace(0.0, 2 * math.pi, n_phi, endpoint=False)
    ring = np.stack([np.outer(r, np.cos(phi)) + centre[0], np.outer(r, np.sin(phi)) + centre[1],
                     np.repeat(z[:, None], n_phi, 1)], -1).reshape(-1, 3)
    n = len(s)
    top = [centre[0], centre[1], length]
    verts = np.vstack([ring, [centre[0], centre[1], 0.0], top])
    i = np.arange(n - 1)[:, None] * n_phi
    j = np.arange(n_phi)[None, :]
    jn = (j + 1) % n_phi
    side = np.concatenate([np.stack([i + j, i + n_phi + jn, i + jn], -1).reshape(-1, 3),
                           np.stack([i + j, i + n_phi + j, i + n_phi + jn], -1).reshape(-1, 3)])
    jj = np.arange(n_phi)
    last = (n - 1) * n_phi
    base = np.stack([np.full(n_phi, n * n_phi), last + (jj + 1) % n_phi, last + jj], -1)
    cap = np.stack([jj, (jj + 1) % n_phi, np.full(n_phi, n * n_phi + 1)], -1)
    mesh = trimesh.Trimesh(verts, np.concatenate([side, base, cap]), process=False)
    if not tip:  # flat distal end: a fan over the first ring's centre
        mesh.vertices[-1] = [centre[0], centre[1], z[0]]
    if mesh.volume < 0:
        mesh.invert()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    return mesh


def capped(profile: Callable[[np.ndarray], np.ndarray], cap_mm: float
           ) -> Callable[[np.ndarray], np.ndarray]:
    """``profile`` with an elliptical end cap of depth ``cap_mm`` (radius 0 at the tip)."""
    def r(s: np.ndarray) -> np.ndarray:
        u = np.clip(s / cap_mm, 0.0, 1.0)
        return np.asarray(profile(s) * np.sqrt(1.0 - (1.0 - u) ** 2))
    return r


def cylinder(r: float = 50.0, h: float = 200.0, centre: tuple[float, float] = (3.0, -7.0)
             ) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=r, height=h, sections=N)
    m.apply_translation([centre[0], centre[1], h / 2.0])
    return m


def poly_perimeter(r: float) -> float:
    return 2 * N * r * math.sin(math.pi / N)


def poly_area(r: float) -> float:
    return 0.5 * N * r * r * math.sin(2 * math.pi / N)


def cone_r(s: np.ndarray) -> np.ndarray:
    return 25.0 + 25.0 * s / 150.0


# ----------------------------------------------------------------------------- levels
def test_levels_on_cylinder_exact() -> None:
    m = cylinder()
    levels = measure_levels(m, [("MPT", 160.0), ("mid", 100.0), ("low", 20.0)])
    assert [lv.name for lv in levels] == ["MPT", "mid", "low"]
    for lv, d in zip(levels, (40.0, 100.0, 180.0), strict=True):
        assert lv.from_distal_mm == pytest.approx(d, abs=1e-9)
        assert lv.perimeter_mm == pytest.approx(poly_perimeter(50.0), rel=1e-9)
        assert lv.area_mm2 == pytest.approx(poly_area(50.0), rel=1e-9)
        assert lv.width_ml_mm == pytest.approx(100.0, abs=0.005)
        assert lv.width_ap_mm == pytest.approx(100.0, abs=0.005)
    back = LevelMeasurement.from_json(levels[0].to_json())
    assert back == levels[0]


def test_level_widths_follow_the_sections_principal_axes() -> None:
    m = cylinder(centre=(0.0, 0.0))
    m.apply_transform(np.diag([1.3, 0.8, 1.0, 1.0]))  # ellipse a = 65, b = 40
    m.apply_transform(trimesh.transformations.rotation_matrix(math.radians(30), [0, 0, 1]))
    m.apply_translation([12.0, -4.0, 0.0])
    (lv,) = measure_levels(m, [("x", 90.0)])
    a, b = 65.0, 40.0
    h = ((a - b) / (a + b)) ** 2
    ramanujan = math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    assert lv.perimeter_mm == pytest.approx(ramanujan, rel=5e-4)
    assert lv.area_mm2 == pytest.approx(math.pi * a * b, rel=5e-4)
    assert lv.width_ml_mm == pytest.approx(2 * a, abs=0.01)
    assert lv.width_ap_mm == pytest.approx(2 * b, abs=0.01)
    assert lv.ml_angle_deg == pytest.approx(30.0, abs=0.01)


def test_levels_on_cone_frustum_analytic() -> None:
    m = revolved(cone_r, 150.0)
    levels = measure_levels(m, [(f"d{d}", 150.0 - d) for d in (10.0, 75.0, 140.0)],
                            distal_height_mm=150.0)
    for lv, d in zip(levels, (10.0, 75.0, 140.0), strict=True):
        r = float(cone_r(np.array(d)))
        assert lv.perimeter_mm == pytest.approx(2 * math.pi * r, rel=5e-4)
        assert lv.area_mm2 == pytest.approx(math.pi * r * r, rel=5e-4)
        assert lv.width_ml_mm == pytest.approx(2 * r, abs=0.01)


def test_level_outside_the_mesh_is_an_input_error() -> None:
    with pytest.raises(InputError, match=r"level 'far'.*misses the mesh"):
        measure_levels(cylinder(), [("far", 250.0)])


@pytest.mark.parametrize(("profile", "expected"), [
    (capped(lambda s: 50.0 + 0.0 * s, 20.0), "cylindrical"),
    (capped(cone_r, 15.0), "conical"),
    (capped(lambda s: 42.0 + 12.0 * np.exp(-(((s - 35.0) / 22.0) ** 2)), 20.0), "bulbous"),
])
def test_shape_class(profile: Callable[[np.ndarray], np.ndarray], expected: str) -> None:
    m = revolved(profile, 150.0)
    s, p = perimeter_profile(m, 150.0, 0.0)
    assert shape_class(s, p) == expected
    # the analytic profile gives the same class
    assert shape_class(s, 2 * math.pi * profile(s)) == expected


def test_named_levels_from_scan_yaml_and_residual_length() -> None:
    m = revolved(capped(cone_r, 15.0), 150.0, centre=(5.0, 2.0))
    roi = from_dict(RoiSpec, {"length_mm": 140.0,
                              "levels": {"MPT": [40.0, -3.0, 20.0], "mid": 70}}, "scan.yaml")
    roi.check("scan.yaml")
    figs = measure_named_levels(m, roi, np.eye(4), 150.0, 10.0)
    mpt, mid = figs.levels
    assert (mpt.name, mpt.height_mm, mpt.from_distal_mm) == ("MPT", 20.0, 130.0)
    assert mid.height_mm == pytest.approx(80.0) and mid.from_distal_mm == pytest.approx(70.0)
    assert figs.residual_limb_length_mm == pytest.approx(130.0)
    assert figs.length_from == "MPT" and figs.reference == "cut"
    assert figs.shape_class == "conical"
    assert mid.perimeter_mm == pytest.approx(2 * math.pi * float(cone_r(np.array(70.0))),
                                             rel=5e-4)


def test_default_levels_every_step_from_the_reference() -> None:
    heights, ref, ref_h = level_heights(RoiSpec(length_mm=130.0), np.eye(4), 150.0, 20.0, 50.0)
    assert ref == "cut" and ref_h == 20.0
    assert heights == [("cut", 20.0), ("cut-50", 70.0), ("cut-100", 120.0)]
    heights, ref, _ = level_heights(RoiSpec(landmark_mm=(1.0, 2.0, 30.0)), np.eye(4), 150.0,
                                    30.0, 50.0)
    assert ref == "landmark" and [h for _, h in heights] == [30.0, 80.0, 130.0]


@pytest.mark.parametrize("levels", [{"MPT": -5}, {"MPT": "high"}, {"MPT": [1, 2]},
                                    {"9x": 50}, {"MPT": True}])
def test_bad_levels_in_scan_yaml_are_config_errors(levels: dict[str, object]) -> None:
    roi = from_dict(RoiSpec, {"levels": levels}, "scan.yaml")
    with pytest.raises(ConfigError, match=r"scan\.yaml: 'roi\.levels"):
        roi.check("scan.yaml")


def test_measure_config_ranges() -> None:
    with pytest.raises(ConfigError, match="aop_spokes"):
        from_dict(MeasureConfig, {"aop_spokes": 2}, "cfg.yaml")
    with pytest.raises(ConfigError, match="aop_slice_mm"):
        from_dict(MeasureConfig, {"aop_slice_mm": 0.0}, "cfg.yaml")


# ----------------------------------------------------------------------------- AOP
def _mesh_volume_above(mesh: trimesh.Trimesh, height: float) -> float:
    part, _ = _clip_above(mesh, height)
    return float(part.volume)


def test_aop_round_trip_cylinder_radii_and_volume() -> None:
    m = cylinder()
    shape, text = write_aop(m, None, None, 72, "RIGHT", {"MPT": [[3.0, 43.0, 150.0]]},
                            ["a test"], slice_mm=5.0)
    back = read_aop(text)
    assert back.side == "RIGHT" and back.radii.shape == (41, 72)
    assert np.array_equal(back.angles_deg, shape.angles_deg)
    assert back.heights_mm[0] == 0.0 and back.heights_mm[-1] == pytest.approx(200.0)
    assert np.abs(back.radii - 50.0).max() < 0.05
    assert "a test" in back.comments
    # the landmark 50 mm from the axis along +y of the axial frame (-y of the AOP's)
    assert back.landmarks["MPT"] == pytest.approx(np.array([[50.0, -90.0, 50.0]]))
    vol = back.volume_mm3()
    assert vol == pytest.approx(m.volume, rel=2e-3)


@pytest.mark.parametrize("n_spokes", [72, 180])
def test_aop_round_trip_capped_cone(n_spokes: int) -> None:
    m = revolved(capped(cone_r, 15.0), 150.0, centre=(-6.0, 9.0))
    L = 120.0
    shape, text = write_aop(m, None, None, n_spokes, "LEFT", slice_mm=4.0, length_mm=L,
                            distal_height_mm=150.0)
    back = read_aop(text)
    analytic = capped(cone_r, 15.0)(back.heights_mm)
    err = np.abs(back.radii - analytic[:, None]).max()
    assert err < 0.05
    z_top = float(back.heights_mm[-1])
    assert z_top == pytest.approx(L)
    ref = _mesh_volume_above(m, 150.0 - z_top)
    assert back.volume_mm3() == pytest.approx(ref, rel=2e-3)
    assert shape.off_axis_slices == 0


def test_aop_regular_spokes_follow_ampscans_order() -> None:
    angles, d = regular_spokes(72)
    assert d == 5.0 and angles[0] == 265.0 and angles[-1] == -90.0


def test_aop_undercut_is_flattened_to_the_outer_surface() -> None:
    # a waist (undercut seen from below) does not matter along a spoke; two bodies
    # side by side on one spoke: the outer one is the radius
    inner = cylinder(20.0, 100.0, (0.0, 0.0))
    outer_ring = trimesh.creation.annulus(r_min=30.0, r_max=40.0, height=100.0, sections=N)
    outer_ring.apply_translation([0.0, 0.0, 50.0])
    both = trimesh.util.concatenate([inner, outer_ring])
    assert isinstance(both, trimesh.Trimesh)
    shape = sample_aop(both, n_spokes=36, slice_mm=10.0, distal_height_mm=100.0,
                       centre_xy=(0.0, 0.0))
    assert np.abs(shape.radii[1:-1] - 40.0).max() < 0.05


def test_aop_axis_outside_the_limb_is_an_input_error() -> None:
    with pytest.raises(InputError, match="axis leaves its section"):
        sample_aop(cylinder(), centre_xy=(200.0, 0.0))


def test_read_aop_explicit_spokes_slices_and_landmarks() -> None:
    text = "\r\n".join(["AAOP1", "AAOP1", "hand written", "END COMMENTS", "CYLINDRICAL", "left",
                        "2", "TIB ", "2", "10", "0", "5", "12", "90", "6", "MPT", "0",
                        "4", "0", "0", "90", "180", "270",
                        "2", "0", "0", "7.5",
                        "1", "1", "1", "1", "2", "2 0.3", "2", "2", ""])
    s = read_aop(text)
    assert s.side == "LEFT" and s.comments == ["hand written"]
    assert list(s.landmarks) == ["TIB", "MPT"]
    assert s.landmarks["TIB"].tolist() == [[10.0, 0.0, 5.0], [12.0, 90.0, 6.0]]
    assert s.angles_deg.tolist() == [0.0, 90.0, 180.0, 270.0]
    assert s.heights_mm.tolist() == [0.0, 7.5]
    assert s.radii.tolist() == [[1, 1, 1, 1], [2, 2, 2, 2]]
    assert s.slice_areas().tolist() == pytest.approx([2.0, 8.0])
    assert s.volume_mm3() == pytest.approx(7.5 * 5.0)
    # and it writes back to the same shape
    again = read_aop(format_aop(s))
    assert np.array_equal(again.radii, s.radii) and again.landmarks.keys() == s.landmarks.keys()


GOOD = ["AAOP1", "END COMMENTS", "CYLINDRICAL", "NONE", "0", "4", "90.0", "2", "5.0",
        *(["3"] * 8)]


@pytest.mark.parametrize(("edit", "match"), [
    (lambda ln: ["AOP2", *ln[1:]], "line 1: expected the header 'AAOP1'"),
    (lambda ln: [ln[0], "a comment"], "ends where 'END COMMENTS' should be"),
    (lambda ln: [*ln[:2], "CARTESIAN", *ln[3:]], "line 3: expected 'CYLINDRICAL'"),
    (lambda ln: [*ln[:3], "BOTH", *ln[4:]], "line 4: expected the side"),
    (lambda ln: [*ln[:5], "four", *ln[6:]], "line 6: expected the number of spokes"),
    (lambda ln: [*ln[:5], "4.5", *ln[6:]], "line 6: expected the number of spokes"),
    (lambda ln: [*ln[:6], "120", *ln[7:]], "line 7: expected the spoke spacing"),
    (lambda ln: ln[:-1], "ends where a radius"),
    (lambda ln: [*ln[:-1], "-1"], "line 17: expected a radius"),
    (lambda ln: [*ln[:-1], "nan"], "line 17: expected a radius"),
    (lambda ln: [*ln, "3"], "line 18: expected the end of the file"),
    (lambda ln: [*ln[:8], "0", "5", "2", *ln[9:]], "slice heights do not increase"),
])
def test_bad_aop_files_are_input_errors(edit: Callable[[list[str]], list[str]],
                                        match: str) -> None:
    assert read_aop("\n".join(GOOD)).radii.shape == (2, 4)
    with pytest.raises(InputError, match=match) as exc:
        read_aop("\n".join(edit(list(GOOD))), "limb.aop")
    assert "\n" not in exc.value.one_line()


# ----------------------------------------------------------------------------- stage
CAMERA = "model: PINHOLE\nwidth: 640\nheight: 480\nfx: 500.0\nfy: 500.0\ncx: 319.5\ncy: 239.5\n"


def test_measure_stage_writes_levels_and_limb_aop(tmp_path: Path) -> None:
    folder = tmp_path / "scan"
    folder.mkdir()
    (folder / "camera.yaml").write_text(CAMERA)
    roi = RoiSpec(length_mm=120.0, levels={"MPT": 110.0, "mid": 60.0})
    info = ScanInfo(limb="TT", roi=roi, side="left")
    scan_input = ScanInput(folder=folder, kind="video", media=(folder / "video.mp4",),
                           camera_yaml=folder / "camera.yaml",
                           camera=CameraIntrinsics("PINHOLE", 640, 480, 500.0, 500.0, 319.5,
                                                   239.5), scan_yaml=None, info=info)
    scan = ScanFolder(folder, tmp_path / "work")
    scan.create()
    scan.stage_dir("smooth").mkdir(parents=True)
    limb = revolved(capped(cone_r, 15.0), 150.0, ds=1.0, n_phi=128)
    scan.save_limb_mesh(limb)
    summary = measure(scan, PipelineConfig(), scan_input)
    assert summary["shape_class"] == "conical"
    assert summary["residual_limb_length_mm"] == pytest.approx(110.0, abs=0.5)
    scan.publish_results()
    doc = Measurements.from_json(scan.load_measurements() or {})
    assert doc.levels is not None and [lv.name for lv in doc.levels.levels] == ["MPT", "mid"]
    assert doc.levels.levels[1].perimeter_mm == pytest.approx(
        2 * math.pi * float(cone_r(np.array(60.0))), rel=2e-3)
    csv_rows = scan.result_file("measurements.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + 10 + 2 and csv_rows[-1].split(",")[9] == "mid"
    shape = read_aop(scan.result_file("limb.aop").read_text())
    assert shape.side == "LEFT" and shape.heights_mm[-1] == pytest.approx(120.0)
    assert any("z = 0 at the distal end" in c for c in shape.comments)
    report = scan.load_report("measure") or {}
    assert report["aop"]["slices"] == 25 and report["aop"]["side"] == "LEFT"
    assert report["measurements"]["shape_class"] == "conical"
    assert shape.volume_mm3() / 1000.0 == pytest.approx(doc.volume_ml, rel=5e-3)
