"""Stage E `dense`: backend selection, OpenMVS command lines, the built-in backend end to end
on an analytic textured scene, and one-line errors for bad inputs."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from limbscan.config import PipelineConfig, build_config
from limbscan.dense import openmvs
from limbscan.dense.builtin import BuiltinParams, reconstruct
from limbscan.dense.model import load_sfm_views
from limbscan.dense.stereo import refine_ncc
from limbscan.dense.views import View, select_pairs, select_references
from limbscan.errors import LimbscanError, MissingToolError, StageError
from limbscan.inputs import inspect_folder
from limbscan.scanfolder import ScanFolder
from limbscan.stages.dense import reconstruct_dense
from limbscan.synth.scenes.dome import ground_truth_mesh, scene_views


@pytest.fixture(scope="module")
def views() -> list[View]:
    return scene_views(w=256, h=192, f=265.0, per_ring=12)


def _distances(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


# ------------------------------------------------------------------ backend selection
def test_choose_backend(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIMBSCAN_CACHE", str(tmp_path / "no-cache"))  # no cache build either
    assert openmvs.choose_backend("auto", openmvs_available=False) == "builtin"
    assert openmvs.choose_backend("auto", openmvs_available=True) == "openmvs"
    assert openmvs.choose_backend("builtin", openmvs_available=True) == "builtin"
    assert openmvs.choose_backend("openmvs", openmvs_available=True) == "openmvs"
    with pytest.raises(MissingToolError) as err:
        openmvs.choose_backend("openmvs", openmvs_available=False)
    line = err.value.one_line()
    assert "\n" not in line and "DensifyPointCloud" in line and "OPENMVS_BIN" in line


def _fake_tools(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in openmvs.TOOLS:
        p = folder / name
        p.write_text("#!/bin/sh\necho 'OpenMVS x64 v2.3.0'\n")
        p.chmod(p.stat().st_mode | stat.S_IXUSR)


def test_find_openmvs_via_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("OPENMVS_BIN", raising=False)
    monkeypatch.setenv("LIMBSCAN_CACHE", str(tmp_path / "no-cache"))
    assert openmvs.find_openmvs(required=False) is None
    with pytest.raises(MissingToolError):
        openmvs.find_openmvs(required=True)
    _fake_tools(tmp_path / "bin")
    monkeypatch.setenv("OPENMVS_BIN", str(tmp_path / "bin"))
    found = openmvs.find_openmvs(required=True)
    assert found is not None and set(found) == set(openmvs.TOOLS)
    assert openmvs.tool_version(found["DensifyPointCloud"]) == "2.3.0"


def test_openmvs_command_lines(tmp_path: Path) -> None:
    job = openmvs.OpenMVSJob(tmp_path / "mvs", resolution_level=2, max_resolution=1600, threads=3)
    iface = openmvs.interface_command(Path("/opt/InterfaceCOLMAP"), job)
    assert iface[:5] == ["/opt/InterfaceCOLMAP", "-i", str(job.colmap_dir), "-o", str(job.scene)]
    assert iface[iface.index("--image-folder") + 1] == str(job.images_dir)
    dens = openmvs.densify_command(Path("DensifyPointCloud"), job)
    opts = dict(zip(dens[1::2], dens[2::2], strict=False))
    assert opts["-i"] == str(job.scene) and opts["-o"] == str(job.dense_scene)
    assert opts["--resolution-level"] == "2" and opts["--max-resolution"] == "1600"
    assert opts["--mask-path"] == str(job.masks_dir) and opts["--ignore-mask-label"] == "0"
    assert opts["--max-threads"] == "3"
    mesh = openmvs.mesh_command(Path("ReconstructMesh"), job)
    assert mesh[mesh.index("-i") + 1] == str(job.dense_scene)
    assert all(isinstance(a, str) for a in iface + dens + mesh)


def test_forcing_openmvs_without_binaries_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                      ) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("OPENMVS_BIN", raising=False)
    monkeypatch.setenv("LIMBSCAN_CACHE", str(tmp_path / "no-cache"))
    folder, scan, _ = _scan_folder(tmp_path, [])
    config = build_config("ci", scan_overrides={"dense": {"backend": "openmvs"}})
    with pytest.raises(MissingToolError) as err, scan.building("dense"):
        reconstruct_dense(scan, config, inspect_folder(folder))
    assert "\n" not in err.value.one_line() and "openmvs" in err.value.one_line().lower()


@pytest.mark.skipif(openmvs.find_openmvs(required=False) is None, reason="OpenMVS binaries not installed")
def test_openmvs_backend_end_to_end(tmp_path: Path, views: list[View]) -> None:
    folder, scan, _ = _scan_folder(tmp_path, views)
    config = build_config("ci", scan_overrides={"dense": {"backend": "openmvs"}})
    with scan.building("dense"):
        summary = reconstruct_dense(scan, config, inspect_folder(folder))
    assert summary["backend"] == "openmvs"
    # Measured (OpenMVS 2.3.0 from scripts/build_openmvs.sh, 2026-12-18): points RMSE 0.29 mm;
    # mesh vertices median 0.22 mm, 90th percentile 0.76 mm. The mesh's RMSE (1.9 mm) is no
    # measure: ReconstructMesh closes the dome's open base with coarse triangles far from it
    # (in the pipeline the smooth stage cuts the base off).
    points = np.asarray(o3d.io.read_point_cloud(str(scan.dense_points)).points)
    assert len(points) > 5000
    assert np.sqrt(np.mean(_distances(points, ground_truth_mesh()) ** 2)) < 0.6
    mesh = trimesh.load(str(scan.dense_mesh), force="mesh")
    d = _distances(mesh.vertices, ground_truth_mesh())
    assert np.median(d) < 0.45 and np.percentile(d, 90) < 1.5


# ------------------------------------------------------------------ view selection
def test_references_and_pairs(views: list[View]) -> None:
    target = np.array([3.0, -2.0, 50.0])
    refs = select_references(views, 12, target)
    assert len(set(refs)) == 12
    rings = {views[i].name.split("_")[0] for i in refs}
    assert rings == {"v0", "v1", "v2"}  # spread over all heights
    pairs = select_pairs(views, refs, target, per_ref=2)
    assert len(pairs) >= 20
    for p in pairs:
        assert 6.0 <= p.angle_deg <= 30.0 and p.ref != p.src
    # wider pairs, four partners: distinct, and more of them
    wide = select_pairs(views, refs, target, (6.0, 45.0), per_ref=4)
    partners: dict[int, list[int]] = {}
    for p in wide:
        assert 6.0 <= p.angle_deg <= 45.0 and p.ref != p.src
        partners.setdefault(p.ref, []).append(p.src)
    assert all(len(set(s)) == len(s) <= 4 for s in partners.values())
    assert len(wide) > len(pairs)


# ------------------------------------------------------------------ built-in backend
@pytest.mark.parametrize("bounded", [False, True])
def test_builtin_reconstructs_scene_accurately(views: list[View], bounded: bool) -> None:
    """Without sparse points the depth search spans the object frame; with them (here 2000
    noisy surface points standing in for SfM's) it is bounded by the limb's box."""
    params = BuiltinParams(num_views=12, carve_views=36, voxel_mm=1.0, limb_above_mm=8.0)
    sparse = None
    if bounded:
        rng = np.random.default_rng(5)
        surface = ground_truth_mesh().vertices
        sparse = (surface[rng.choice(len(surface), 2000)] + rng.normal(0, 0.3, (2000, 3))).T
    result = reconstruct(views, params, sparse)
    assert (result.report["search_box_mm"] is not None) == bounded
    mesh = result.mesh
    assert mesh.is_watertight
    gt = ground_truth_mesh()
    upper = mesh.vertices[mesh.vertices[:, 2] > 2.0]
    d = _distances(upper, gt)
    rmse = float(np.sqrt(np.mean(d ** 2)))
    assert rmse < 0.6, rmse
    assert np.percentile(d, 99) < 2.0
    # The whole dome above the base is covered: no holes (the worst point, a 2.3 mm dent low
    # on the side where few depths survive, is within the stage's 2.5 mm Hausdorff target).
    gt_pts = gt.vertices[gt.vertices[:, 2] > 2.0]
    assert _distances(gt_pts, mesh).max() < 2.5
    rep = result.report
    assert rep["depth_maps"] >= 12 and rep["points"] > 10_000 and rep["watertight"]
    assert set(rep["times_s"]) >= {"hull_s", "depth_s", "filter_s", "fusion_s", "mesh_s", "total_s"}


@pytest.mark.parametrize("swap", [False, True])
def test_wide_pair_keeps_an_off_centre_object_in_frame(swap: bool) -> None:
    """A pair 40 degrees apart with the dome near the image's side: the rectifying rotation
    (about 20 degrees each) moves it by ~120 px, out of a rectified image of the original
    size and principal point (0 % covered; 5-19 % with the dome centred). The rectified
    frame follows the mask: most of the dome gets depths, and right ones."""
    from limbscan.dense.stereo import compute_depth
    from limbscan.synth.cameras import look_at
    from limbscan.synth.scenes.dome import AXES, CENTER, TARGET, render

    w, h, f, dist = 320, 240, 330.0, 430.0
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    views = []
    for az in (np.radians(-20.0), np.radians(20.0)):
        e = np.radians(20.0)
        c = TARGET + dist * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
        side = np.array([-np.sin(az), np.cos(az), 0.0])  # the dome lands near the image's side
        R, t = look_at(c, TARGET + 95.0 * side)
        img, mask = render(K, R, t, w, h)
        views.append(View(f"az{np.degrees(az):+.0f}", img, mask, K.copy(), R, t))
    ref, src = views[::-1] if swap else views
    zc = float((ref.R @ TARGET + ref.t)[2])
    dm = compute_depth(ref, src, (zc - 80.0, zc + 80.0))
    assert dm is not None
    pts, _ = dm.points()
    u, v, _z = ref.project(pts)
    covered = np.zeros(ref.mask.shape, bool)
    inside = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    covered[np.rint(v[inside]).astype(int), np.rint(u[inside]).astype(int)] = True
    core = cv2.erode(ref.mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert covered[core].mean() > 0.5, covered[core].mean()  # was 0 (0.05-0.19 centred)
    # the depths lie on the ellipsoid: |(p - c) / axes| = 1
    r = np.linalg.norm((pts.T - CENTER) / AXES, axis=1)
    assert np.median(np.abs(r - 1.0)) * AXES.min() < 0.3


def test_limb_roi_from_sparse_points() -> None:
    from limbscan.dense.builtin import limb_roi

    rng = np.random.default_rng(3)
    limb = rng.uniform([-40, -30, 10], [40, 30, 150], size=(400, 3))
    base = rng.uniform([-150, -150, -0.5], [150, 150, 0.5], size=(2000, 3))  # marker points
    stray = np.array([[900.0, 0.0, 50.0], [-150, 90, 12], [120, -140, 9]])  # mismatches
    p = BuiltinParams(roi_margin_mm=25.0, limb_above_mm=8.0, z_min_mm=-2.0)
    box = limb_roi(np.vstack([limb, base, stray]).T, p)
    assert box is not None
    assert np.allclose(box.lo, [-65, -55, -2], atol=2) and np.allclose(box.hi, [65, 55, 175], atol=2)
    assert limb_roi(limb[:20].T, p) is None  # too few points: the search is not bounded
    assert limb_roi(None, p) is None
    ring = np.column_stack([50 * np.cos(t := rng.uniform(0, 2 * np.pi, 300)), 50 * np.sin(t),
                            rng.uniform(10, 150, 300)])
    assert limb_roi(ring.T, p) is not None
    one_side = ring[np.cos(t) > 0.2]  # points on one side only: it would cut the other off
    assert limb_roi(one_side.T, p) is None


def test_ncc_refinement_recovers_a_dome_that_matching_flattened() -> None:
    # a textured dome in disparity (4 px + a 2.5 px bump); the matcher's smoothness has
    # flattened it to half its height. One parabola step of 1 px only follows the window's
    # mean and leaves the apex 0.17 px short (too far away: the ci tips came out 0.2-0.3 mm
    # inside); the 1, 0.5, 0.25 px steps move each window by its own fit and recover it.
    rng = np.random.default_rng(0)
    h, w = 160, 220
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 60)).astype(np.float32), (0, 0), 1.2)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bump = np.exp(-((xx - 110) ** 2 + (yy - 80) ** 2) / (2 * 25.0 ** 2)).astype(np.float32)
    dome = 4.0 + 2.5 * bump
    left = cv2.remap(texture, xx + 20, yy, cv2.INTER_CUBIC)
    x_src = xx.copy()  # right(u) = left(x) where u = x - d(x)
    for _ in range(20):
        x_src = xx + cv2.remap(dome, x_src, yy, cv2.INTER_LINEAR)
    right = cv2.remap(texture, x_src + 20, yy, cv2.INTER_CUBIC)
    valid = np.zeros((h, w), bool)
    valid[10:-10, 10:-10] = True
    start = (4.0 + 1.25 * bump).astype(np.float32)
    apex = ((xx - 110) ** 2 + (yy - 80) ** 2 < 15 ** 2) & valid

    def apex_error(steps: tuple[float, ...]) -> tuple[float, float]:
        out = refine_ncc(left, right, start, valid, 7, 0.5, steps)
        kept = valid & (out != 0)
        assert kept.mean() > 0.9 * valid.mean()
        err = out - dome
        return float(err[apex & kept].mean()), float(np.sqrt(np.mean(err[kept] ** 2)))

    one_bias, _ = apex_error((1.0,))
    bias, rms = apex_error((1.0, 0.5, 0.25))
    assert one_bias < -0.1
    assert abs(bias) < 0.04
    assert rms < 0.25


def test_ray_normal_cos_of_planes() -> None:
    from limbscan.dense.stereo import ray_normal_cos

    K = np.array([[200.0, 0, 64], [0, 200.0, 48], [0, 0, 1]])
    h, w = 96, 128
    flat = np.full((h, w), 500.0, np.float32)
    cos = ray_normal_cos(flat, K, 2)
    # A plane z = 500 seen head-on: cos = the ray's angle to the optical axis (~1 at the centre).
    assert abs(cos[48, 64] - 1.0) < 1e-3 and cos[0, 0] == 0.0
    # Plane tilted 60 degrees about the y axis: z = 500 + tan(60) * x.
    u = (np.arange(w) - 64.0) / 200.0
    z = 500.0 / (1.0 - np.tan(np.radians(60.0)) * u)
    tilted = np.broadcast_to(z[None, :], (h, w)).astype(np.float32).copy()
    assert abs(ray_normal_cos(tilted, K, 2)[48, 64] - 0.5) < 0.01
    holed = flat.copy()
    holed[48, 66] = 0.0  # a missing neighbour leaves no normal
    assert ray_normal_cos(holed, K, 2)[48, 64] == 0.0


def test_consistency_neighbours_skip_the_reverse_pair() -> None:
    from limbscan.dense.builtin import consistency_neighbours
    from limbscan.dense.stereo import DepthMap

    def cam(az_deg: float) -> tuple[np.ndarray, np.ndarray]:
        # a camera 500 mm from the origin at azimuth az, looking at the origin
        c = 500.0 * np.array([np.cos(np.radians(az_deg)), np.sin(np.radians(az_deg)), 0.0])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        return R, -R @ c

    az = {"a": 0.0, "b": 10.0, "c": 20.0, "d": 60.0}
    pairs = [("a", "b"), ("b", "a"), ("a", "c"), ("c", "a"), ("b", "c"), ("d", "c")]
    depths = [DepthMap(ref, np.zeros((4, 4), np.float32), np.eye(3), *cam(az[ref]), source=src)
              for ref, src in pairs]
    neigh = consistency_neighbours(depths, np.zeros(3), 3)
    # a<-b is never confirmed by b<-a (the same match), but by the other maps of a and b
    assert 1 not in neigh[0] and set(neigh[0]) == {2, 4, 3}
    assert 0 not in neigh[1] and 2 not in neigh[3]
    assert all(i not in n for i, n in enumerate(neigh))


def test_spread_fills_and_smooths() -> None:
    from limbscan.dense.fusion import spread

    g = np.stack(np.meshgrid(*[np.arange(6, dtype=np.float32)] * 3, indexing="ij")).reshape(3, -1)
    tsdf = (g[2] - 2.5).astype(np.float32)  # a plane at z = 2.5 voxels
    weight = np.ones_like(tsdf)
    hole = int(np.flatnonzero((g[0] == 3) & (g[1] == 3) & (g[2] == 4))[0])
    tsdf[hole], weight[hole] = 0.0, 0.0
    t, w = spread(g, 1.0, tsdf, weight, 1, fill_only=True)
    assert w[hole] > 0 and abs(t[hole] - 1.5) < 1e-5
    keep = weight > 0
    assert np.array_equal(t[keep], tsdf[keep])
    t2, _ = spread(g, 1.0, tsdf, weight, 1, fill_only=False)
    inner = (g[0] == 2) & (g[1] == 2) & (g[2] == 2)
    assert abs(t2[inner][0] - (-0.5)) < 1e-5  # a plane stays where it is
    t3, _ = spread(g, 1.0, tsdf, weight, 2, fill_only=False, sigma=1.0)
    assert abs(t3[inner][0] - (-0.5)) < 0.05 and t3[hole] > 1.0


def test_builtin_rejects_bad_views(views: list[View]) -> None:
    with pytest.raises(StageError) as err:
        reconstruct(views[:2])
    assert "posed views" in err.value.one_line()
    empty = [View(v.name, v.image, np.zeros_like(v.mask), v.K, v.R, v.t) for v in views[:6]]
    with pytest.raises(StageError) as err:
        reconstruct(empty)
    assert "mask" in err.value.one_line() and "\n" not in err.value.one_line()


# ------------------------------------------------------------------ stage wrapper
CAMERA_YAML = "model: PINHOLE\nwidth: {w}\nheight: {h}\nfx: {f}\nfy: {f}\ncx: {cx}\ncy: {cy}\n"


def _write_model(model: Path, views: list[View]) -> None:
    model.mkdir(parents=True, exist_ok=True)
    w, h = views[0].size if views else (256, 192)
    K = views[0].K if views else np.array([[265.0, 0, 127.5], [0, 265.0, 95.5], [0, 0, 1]])
    # COLMAP's pixel centres are at +0.5: its principal point is OpenCV's + 0.5
    (model / "cameras.txt").write_text(f"1 PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} "
                                       f"{K[1, 2] + 0.5}\n")
    lines = []
    for i, v in enumerate(views, 1):
        x, y, z, qw = Rotation.from_matrix(v.R).as_quat()
        lines.append(f"{i} {qw} {x} {y} {z} {v.t[0]} {v.t[1]} {v.t[2]} 1 {v.name}.png\n\n")
    (model / "images.txt").write_text("".join(lines))
    (model / "points3D.txt").write_text("")


def _scan_folder(tmp_path: Path, views: list[View], empty_masks: bool = False
                 ) -> tuple[Path, ScanFolder, PipelineConfig]:
    folder = tmp_path / "scan"
    folder.mkdir(parents=True)
    (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(64)))
    (folder / "camera.yaml").write_text(CAMERA_YAML.format(w=256, h=192, f=265.0, cx=127.5, cy=95.5))
    scan = ScanFolder(folder, tmp_path / "work")
    scan.create()
    _write_model(scan.sfm_model_dir, views)
    scan.sfm_images_dir.mkdir(parents=True)
    scan.sfm_masks_dir.mkdir(parents=True)
    for v in views:
        cv2.imwrite(str(scan.sfm_images_dir / f"{v.name}.png"), v.image)
        m = np.zeros_like(v.mask) if empty_masks else v.mask
        cv2.imwrite(str(scan.sfm_masks_dir / f"{v.name}.png"), m.astype(np.uint8) * 255)
    return folder, scan, build_config("ci")


def test_sfm_views_use_opencv_pixel_centres(tmp_path: Path, views: list[View]) -> None:
    # the COLMAP model's principal point is half a pixel larger than the one the views
    # (OpenCV, pixel centres at integers) project with; taken as it is, every depth map
    # was shifted by half a pixel (0.3 mm outward on the tip of a ci scan)
    _, scan, _ = _scan_folder(tmp_path, views[:3])
    loaded = load_sfm_views(scan.load_sfm_model(), scan.sfm_model_dir, scan.sfm_images_dir,
                            scan.sfm_masks_dir)
    assert [v.name for v in loaded] == [f"{v.name}.png" for v in views[:3]]
    for got, want in zip(loaded, views[:3], strict=True):
        np.testing.assert_allclose(got.K, want.K, atol=1e-9)
        np.testing.assert_allclose(got.R, want.R, atol=1e-9)
        np.testing.assert_allclose(got.t, want.t, atol=1e-9)


def test_stage_end_to_end(tmp_path: Path, views: list[View], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OPENMVS_BIN", raising=False)
    monkeypatch.setenv("PATH", os.defpath)
    folder, scan, _ = _scan_folder(tmp_path, views)
    config = build_config("ci", scan_overrides={"dense": {"backend": "auto", "num_views": 12,
                                                     "carve_views": 36}})
    with scan.building("dense"):
        summary = reconstruct_dense(scan, config, inspect_folder(folder))
    assert summary["backend"] == "builtin" and summary["watertight"]
    report = json.loads(scan.dense_report.read_text())
    assert report["views_in"] == len(views) and report["peak_memory_mb"] > 0
    mesh = trimesh.load(str(scan.dense_mesh), force="mesh")
    assert mesh.is_watertight
    d = _distances(mesh.vertices[mesh.vertices[:, 2] > 2.0], ground_truth_mesh())
    assert np.sqrt(np.mean(d ** 2)) < 0.6
    cloud = trimesh.load(str(scan.dense_points))
    assert len(cloud.vertices) == report["points"]
    previews = sorted(scan.dense_previews_dir.glob("*_depth.png"))
    assert 1 <= len(previews) <= 4


def test_stage_errors(tmp_path: Path, views: list[View]) -> None:
    folder, scan, config = _scan_folder(tmp_path / "a", [])
    with pytest.raises(StageError) as err, scan.building("dense"):
        reconstruct_dense(scan, config, inspect_folder(folder))
    assert "no registered images" in err.value.one_line()
    folder, scan, config = _scan_folder(tmp_path / "b", views[:8], empty_masks=True)
    with pytest.raises(LimbscanError) as err2, scan.building("dense"):
        reconstruct_dense(scan, config, inspect_folder(folder))
    assert "mask" in err2.value.one_line() and "\n" not in err2.value.one_line()
