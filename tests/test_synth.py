"""Tests of ``limbscan synth``: phantoms, marker frame, renderer geometry, scan-folder contract."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import trimesh

from limbscan import cli
from limbscan.inputs import InputFolder, inspect_folder
from limbscan.markers.dictionary import get_dictionary
from limbscan.synth import cameras as cm
from limbscan.synth import markers_base as mb
from limbscan.synth import synthesize
from limbscan.synth.phantoms import PARAMETRIC, SHAPES, get_phantom, phantom_info
from limbscan.synth.render import ID_BASE, ID_LIMB, Renderer, build_scene

AMPSCAN = Path("/work/shared/data/limbs/tt_scan_ampscan.stl")
TESTS_STL = Path(__file__).parent / "data" / "tt_scan_ampscan.stl"


def _ampscan() -> Path:
    for p in (TESTS_STL, AMPSCAN):
        if p.is_file():
            return p
    pytest.skip("real limb STL not available")


def _detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    return cv2.aruco.ArucoDetector(get_dictionary("DICT_4X4_50"), params)


# --- phantoms ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", PARAMETRIC)
def test_phantom_watertight_and_analytic_volume(name: str) -> None:
    ph = get_phantom(name)
    mesh = ph.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert ph.analytic_volume_mm3 is not None
    assert abs(mesh.volume / ph.analytic_volume_mm3 - 1.0) < 1e-3
    assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    # realistic sizes: TT about 100-130 mm wide and 150-260 mm long, TF larger
    width = float(np.max(mesh.extents[:2]))
    if ph.limb == "TT":
        assert 100 <= width <= 130 and 150 <= ph.height_mm <= 260
    else:
        assert width > 130 and ph.height_mm > 260


@pytest.mark.parametrize("name", PARAMETRIC)
def test_analytic_volume_matches_a_much_finer_tessellation(name: str) -> None:
    """The closed form is the limit of ever finer tessellations (error ~ 1/n^2)."""
    shape = SHAPES[name]
    fine = shape.mesh(n_phi=1024, dz_mm=0.5, n_cap=256)
    tri = fine.vertices[fine.faces]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    coarse = shape.mesh()
    err_fine = abs(volume / shape.analytic_volume() - 1.0)
    assert err_fine < 2e-5
    assert err_fine < abs(coarse.volume / shape.analytic_volume() - 1.0) / 4


@pytest.mark.parametrize("name", PARAMETRIC)
def test_analytic_roi_volume_and_perimeters_match_the_mesh(name: str) -> None:
    from limbscan.synth.scan import mesh_volume_above

    ph = get_phantom(name)
    shape = SHAPES[name]
    for z in (25.0, 90.0, shape.body_mm + 0.5 * shape.cap_mm):
        above = ph.volume_above(z)
        assert above is not None
        assert abs(above / mesh_volume_above(ph.mesh, z) - 1) < 1e-3
        section = ph.mesh.section(plane_normal=[0, 0, 1], plane_origin=[0, 0, z])
        assert abs(shape.perimeter_at(z) / section.length - 1) < 1e-3
    assert ph.volume_above(0.0) == pytest.approx(ph.analytic_volume_mm3)
    perims = ph.info()["perimeters_mm"]
    assert perims[0]["z_mm"] == 10.0
    assert [p["z_mm"] for p in perims] == list(np.arange(10.0, shape.height_mm, 10.0))


def test_cone_volume_is_frustum_plus_cap() -> None:
    s = SHAPES["tt-conical"]
    frustum = math.pi * s.body_mm / 3 * (s.r_base_mm**2 + s.r_base_mm * s.r_top_mm + s.r_top_mm**2)
    a, c, th0 = s.cap_ellipse()
    # cap volume by direct numerical integration of the ellipse section areas
    z = np.linspace(s.body_mm, s.height_mm, 200001)
    rho2 = a**2 * np.clip(1 - ((z - (s.body_mm - c * math.sin(th0))) / c) ** 2, 0, None)
    cap = float(np.trapezoid(math.pi * rho2, z))
    expected = (frustum + cap) * s.scale_x * s.scale_y
    assert s.analytic_volume() == pytest.approx(expected, rel=1e-6)
    # the cap meets the cone tangentially: same slope at the junction
    assert a * math.cos(th0) == pytest.approx(s.r_top_mm)


def test_ischial_has_an_undercut() -> None:
    ph = get_phantom("tf-ischial")
    v = ph.mesh.vertices
    phi = np.arctan2(v[:, 1], v[:, 0])
    side = v[(np.abs(np.abs(phi) - math.pi) < 0.01) & (v[:, 2] < 200)]
    order = np.argsort(side[:, 2])
    r = np.hypot(side[order, 0], side[order, 1])
    # radius shrinks into the dent, then grows again with height: an overhang (undercut)
    i_min = int(np.argmin(r[(side[order, 2] > 10) & (side[order, 2] < 150)])) + int(
        np.argmax(side[order, 2] > 10))
    assert r[i_min] < r[0] - 10
    assert r[i_min:].max() > r[i_min] + 10


def test_phantom_info_matches_ground_truth_json_fields() -> None:
    info = phantom_info("tt-conical")
    assert info["name"] == "tt-conical" and info["limb"] == "TT"
    assert info["analytic_volume_mm3"] == pytest.approx(SHAPES["tt-conical"].analytic_volume())
    assert info["height_mm"] == pytest.approx(195.0)


def test_mesh_phantom_closed_onto_base() -> None:
    ph = get_phantom(f"mesh:{_ampscan()}")
    m = ph.mesh
    assert m.is_watertight and m.volume > 0
    assert m.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert 200 < ph.height_mm < 270
    # the distal end is up: the cross-section shrinks toward the top
    v = m.vertices
    low = np.ptp(v[v[:, 2] < 0.2 * ph.height_mm][:, :2], axis=0).sum()
    high = np.ptp(v[v[:, 2] > 0.9 * ph.height_mm][:, :2], axis=0).sum()
    assert high < low
    assert ph.base_radius_mm < mb.INNER_RING_MM - 20


# --- marker frame -----------------------------------------------------------------------------

def test_marker_layout_defines_the_marker_frame() -> None:
    lay = mb.layout()
    corners = lay.corners()
    assert sorted(corners) == list(range(32))
    centres = np.array([c.mean(axis=0) for c in corners.values()])
    np.testing.assert_allclose(centres.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.array(list(corners.values()))[..., 2], 0.0)
    c0 = corners[min(corners)].mean(axis=0)
    assert c0[0] > 0 and abs(c0[1]) < 1e-9
    for c in corners.values():
        side = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
        np.testing.assert_allclose(side, 20.0)
        # TL -> TR -> BR runs clockwise seen from +z (like the printed image, y up)
        assert np.cross(c[1] - c[0], c[2] - c[1])[2] < 0


# --- rendering geometry -----------------------------------------------------------------------

def test_projected_marker_corners_match_aruco_detections() -> None:
    ph = get_phantom("tt-conical")
    lay = mb.layout()
    scene = build_scene(ph, lay, seed=0, texels_per_mm=2.0)
    w, h = 1920, 1080
    K = cm.intrinsics(w, h, 27.9, None).K
    renderer = Renderer(scene, w, h)
    corners = lay.corners()
    errors: list[float] = []
    try:
        poses = cm.still_poses(np.random.default_rng(3), 3, 500.0, 80.0)
        for pose in poses[1:]:  # eye-level and high ring
            # geometry check on linear light: the sRGB-encoded frame shows the camera-like
            # shrinking of blurred black outlines (about 0.3 px), which is stage C's job
            lin = renderer.render_linear(K, pose.R, pose.t)
            img = np.clip(np.rint(255.0 * lin), 0, 255).astype(np.uint8)
            found, ids, _ = _detector().detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
            assert ids is not None and len(ids) >= 10
            for c, mid in zip(found, ids.ravel(), strict=True):
                proj = cm.project(K, pose.R, pose.t, corners[int(mid)])
                errors.extend(np.linalg.norm(c[0] - proj, axis=1))
    finally:
        renderer.release()
    assert max(errors) <= 0.5
    assert float(np.median(errors)) < 0.3


@pytest.mark.parametrize("name", [*PARAMETRIC, "mesh"])
def test_each_phantom_renders(name: str) -> None:
    phantom_name = f"mesh:{_ampscan()}" if name == "mesh" else name
    ph = get_phantom(phantom_name)
    lay = mb.layout()
    scene = build_scene(ph, lay, seed=1, texels_per_mm=1.0)
    w, h = 240, 160
    K = cm.intrinsics(w, h, 27.9, None).K
    pose = cm.still_poses(np.random.default_rng(0), 3, 600.0, 0.4 * ph.height_mm)[1]
    renderer = Renderer(scene, w, h)
    try:
        img = renderer.render(K, pose.R, pose.t)
        ids = renderer.render_ids(K, pose.R, pose.t)
    finally:
        renderer.release()
    limb = ids == ID_LIMB
    assert limb.mean() > 0.03 and (ids == ID_BASE).mean() > 0.03
    # the limb mask covers the projection of the mesh's vertices
    uv = cm.project(K, pose.R, pose.t, ph.mesh.vertices[:: max(1, len(ph.mesh.vertices) // 500)])
    inside = (uv[:, 0] >= 1) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < h - 1)
    px = np.rint(uv[inside]).astype(int)
    near = cv2.dilate(ids, np.ones((3, 3), np.uint8))[px[:, 1], px[:, 0]]
    assert np.mean(near >= ID_BASE) > 0.95
    # textured: the limb is not flat-coloured
    assert img[limb].std(axis=0).mean() > 2.0


# --- the command and the scan-folder contract -------------------------------------------------

def _synth(out: Path, seed: int = 3, **overrides: Any) -> InputFolder:
    """A small ci scan of the cylindrical phantom (320x180, 0.5 s unless overridden)."""
    synthesize("tt-cylindrical", out, preset="ci", seed=seed,
               **{"width": 320, "height": 180, "duration_s": 0.5, **overrides})
    return InputFolder(out)


def _decode(video: Path) -> list[np.ndarray]:
    import av

    with av.open(str(video)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def test_synth_command_writes_the_contract_and_is_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    gt = _synth(a, blur_fraction=0.5)
    _synth(b, blur_fraction=0.5)
    scan = inspect_folder(a)
    assert scan.kind == "video" and scan.media[0].name == "video.mp4"
    assert (scan.camera.width, scan.camera.height) == (320, 180)
    assert scan.info.markers.dictionary == "DICT_4X4_50" and scan.info.markers.size_mm == 20.0
    assert scan.info.limb == "TT"
    cams = json.loads(gt.truth_cameras.read_text())
    assert (cams["width"], cams["height"]) == (320, 180)
    assert [f["index"] for f in cams["frames"]] == list(range(15))
    np.testing.assert_allclose(cams["frames"][0]["K"], scan.camera.K)
    for f in cams["frames"]:
        R = np.array(f["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert f["time_s"] == pytest.approx(f["index"] / 30.0)
    markers = json.loads(gt.truth_markers.read_text())
    assert markers["dictionary"] == "DICT_4X4_50" and markers["size_mm"] == 20
    assert len(markers["markers"]) == 32
    mesh = trimesh.load(gt.truth_mesh, force="mesh")
    assert mesh.is_watertight
    info = json.loads(gt.truth_phantom.read_text())
    assert abs(mesh.volume / info["analytic_volume_mm3"] - 1) < 1e-3
    masks = sorted(p.name for p in gt.truth_masks_dir("object").glob("frame_*.png"))
    assert masks and masks == sorted(p.name for p in gt.truth_masks_dir("limb").glob("frame_*.png"))
    assert masks[0] == "frame_000000.png"
    obj = cv2.imread(str(gt.truth_masks_dir("object") / masks[0]), cv2.IMREAD_GRAYSCALE)
    limb = cv2.imread(str(gt.truth_masks_dir("limb") / masks[0]), cv2.IMREAD_GRAYSCALE)
    assert obj.shape == (180, 320) and set(np.unique(obj)) <= {0, 255}
    assert np.all(obj[limb > 0] == 255) and (obj > limb).any() and limb.any()
    # same seed: identical ground truth and identical frames
    for path in (gt.truth_cameras, gt.truth_markers, gt.truth_mesh, gt.truth_phantom, gt.camera_yaml,
                 gt.scan_yaml, *[gt.truth_masks_dir("object") / m for m in masks]):
        rel = path.relative_to(a)
        assert path.read_bytes() == (b / rel).read_bytes(), rel
    fa, fb = _decode(a / "video.mp4"), _decode(b / "video.mp4")
    assert len(fa) == len(fb) == 15
    for x, y in zip(fa, fb, strict=True):
        assert np.array_equal(x, y)
    # blurred frames (recorded per frame) are less sharp than the others
    sharp = [cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var() for x in fa]
    blurred = np.array([f["blurred"] for f in cams["frames"]])
    assert blurred.any() and (~blurred).any()
    assert np.mean(np.array(sharp)[blurred]) < 0.8 * np.mean(np.array(sharp)[~blurred])


def test_synth_different_seed_changes_the_scan(tmp_path: Path) -> None:
    ca = _synth(tmp_path / "a", duration_s=0.1).load_truth_cameras()
    cb = _synth(tmp_path / "b", seed=4, duration_s=0.1).load_truth_cameras()
    assert not np.allclose(ca["frames"][0]["t"], cb["frames"][0]["t"])


def test_distorted_render_matches_opencv_projection() -> None:
    from limbscan.synth.imperfections import DistortionMap

    camera = cm.intrinsics(1920, 1080, 27.9, (-0.08, 0.03))
    dmap = DistortionMap(camera)
    assert dmap.canvas_width > 1920 and dmap.canvas_height > 1080  # barrel: a larger pinhole canvas
    lay = mb.layout()
    scene = build_scene(get_phantom("tt-conical"), lay, seed=0, texels_per_mm=2.0)
    renderer = Renderer(scene, dmap.canvas_width, dmap.canvas_height)
    try:
        pose = cm.still_poses(np.random.default_rng(3), 3, 500.0, 80.0)[2]
        lin = dmap.apply(renderer.render_linear(dmap.canvas_K, pose.R, pose.t))
        img = np.clip(np.rint(255.0 * lin), 0, 255).astype(np.uint8)  # geometry: linear light
    finally:
        renderer.release()
    assert img.shape == (1080, 1920, 3)
    found, ids, _ = _detector().detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    assert ids is not None and len(ids) >= 10
    corners = lay.corners()
    rvec = cv2.Rodrigues(pose.R)[0]
    errors = []
    for c, mid in zip(found, ids.ravel(), strict=True):
        proj, _ = cv2.projectPoints(corners[int(mid)], rvec, pose.t, camera.K, camera.dist)
        errors.extend(np.linalg.norm(c[0] - proj[:, 0], axis=1))
    assert max(errors) <= 0.6 and float(np.median(errors)) < 0.3


def test_distortion_option_writes_an_opencv_camera(tmp_path: Path) -> None:
    out = tmp_path / "d"
    synthesize("tt-conical", out, width=320, height=180, duration_s=0.034, distortion=(-0.08, 0.03))
    scan = inspect_folder(out)
    assert scan.camera.model == "OPENCV" and scan.camera.has_distortion
    assert (scan.camera.k1, scan.camera.k2) == (-0.08, 0.03)
    assert len(_decode(out / "video.mp4")) == 1


def test_stills_preset_writes_jpegs(tmp_path: Path) -> None:
    out = tmp_path / "p"
    synthesize("tf-aqua", out, preset="photo", width=400, height=300, shots=3)
    scan = inspect_folder(out)
    assert scan.kind == "stills" and [p.name for p in scan.media] == [
        "photo_0000.jpg", "photo_0001.jpg", "photo_0002.jpg"]
    cams = InputFolder(out).load_truth_cameras()
    assert [f["ring"] for f in cams["frames"]] == [0, 1, 2]
    assert scan.info.limb == "TF"


def test_photo_condition_options(tmp_path: Path) -> None:
    """--markers, --lens-blur, --sharpen and --shading (the conditions of real photos):
    scan.yaml names the dictionary and size, the markers.json truth has that size, and the
    stills carry the blur, the sharpening halo and the light fall-off."""
    out = tmp_path / "p"
    assert cli.main(["synth", "--phantom", "tt-conical", "--preset", "photo", "--size", "400x300",
                     "--shots", "1", "--markers", "DICT_6X6_250:30", "--lens-blur", "1.5", "--sharpen", "1",
                     "--shading", "0.5", "--out", str(out)]) == 0
    scan = inspect_folder(out)
    assert (scan.info.markers.dictionary, scan.info.markers.size_mm) == ("DICT_6X6_250", 30.0)
    truth = InputFolder(out).load_truth_markers()["markers"]
    c = np.array(truth["0"])
    assert float(np.linalg.norm(c[1] - c[0])) == pytest.approx(30.0)
    assert InputFolder(out).load_truth_synth()["config"]["shading"] == 0.5


def test_photo_condition_imperfections() -> None:
    from limbscan.synth import imperfections as imp

    rng = np.random.default_rng(3)
    flat = np.full((60, 80, 3), 0.5, np.float32)
    shaded = imp.apply_shading(flat, 0.6, rng)
    assert shaded.max() <= 0.5 + 1e-6 and shaded.min() == pytest.approx(0.5 * 0.4, abs=0.02)
    step = np.zeros((40, 40, 3), np.float32)
    step[:, 20:] = 1.0
    blurred = imp.apply_lens_blur(step, 2.0)
    assert 0.05 < blurred[20, 18, 0] < 0.45 and blurred.mean() == pytest.approx(step.mean(), abs=1e-3)
    edge = np.full((40, 40, 3), 60, np.uint8)
    edge[:, 20:] = 190
    sharp = imp.apply_sharpening(cv2.GaussianBlur(edge, (0, 0), 1.0), 1.0)
    assert sharp[20, 22, 0] > 190 and sharp[20, 17, 0] < 60  # halos on both sides


def test_bad_photo_condition_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for extra, words in ((["--shading", "1.5"], "shading 1.5 is not in [0, 0.9]"),
                         (["--markers", "DICT_4X4_50:0"], "must be positive")):
        code = cli.main(["synth", "--phantom", "tt-conical", "--out", str(tmp_path / "o"), *extra])
        err = capsys.readouterr().err.strip()
        assert code != 0 and words in err and len(err.splitlines()) == 1
        assert not (tmp_path / "o").exists()


# --- errors -----------------------------------------------------------------------------------

@pytest.mark.parametrize("phantom, words", [
    ("no-such-phantom", "unknown phantom"),
    ("mesh:/nonexistent/limb.stl", "does not exist"),
    ("mesh:{garbage}", "limb.stl"),
])
def test_bad_arguments_give_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            phantom: str, words: str) -> None:
    garbage = tmp_path / "limb.stl"
    garbage.write_bytes(b"\x00\x01 this is not a mesh")
    code = cli.main(["synth", "--phantom", phantom.format(garbage=garbage), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1 and words in err and err.startswith("limbscan: error:")
    assert not (tmp_path / "o").exists()


def test_existing_output_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert cli.main(["synth", "--phantom", "tt-cylindrical", "--preset", "ci", "--seed", "3",
                     "--size", "320x180", "--duration", "0.5", "--out", str(out)]) != 0
    assert "exists" in capsys.readouterr().err
    assert (out / "keep.txt").exists()


def test_azimuth_gap_option_from_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``limbscan synth --azimuth-gap DEG``: a capture that skips one side (for ``limbscan
    check``); a gap outside 0-270 degrees is a one-line error."""
    out = tmp_path / "gap"
    assert cli.main(["synth", "--phantom", "tt-conical", "--out", str(out), "--size", "320x180",
                     "--duration", "0.1", "--azimuth-gap", "90"]) == 0
    assert json.loads(InputFolder(out).truth_synth.read_text())["config"]["azimuth_gap_deg"] == 90.0
    assert cli.main(["synth", "--phantom", "tt-conical", "--out", str(tmp_path / "bad"), "--size",
                     "320x180", "--duration", "0.1", "--azimuth-gap", "300"]) != 0
    assert "azimuth gap 300.0 deg is not in [0, 270]" in capsys.readouterr().err
