"""The reports' interactive 3D viewer: the mesh travels exactly (or reduced), the page
needs no network, and the viewer renders the mesh in headless Chromium (WebGL in
SwiftShader) with every request to the network routed to nowhere."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from PIL import Image
from scipy import ndimage

from limbscan.viewer import values_to_colors, viewer_html, viewer_library_html, viewer_page

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is installed by scripts/setup.sh")
BACKGROUND = (244, 244, 244)          # the viewer's default clear colour, #f4f4f4
SPEC = re.compile(r"window\.limbscanViewers\|\|\[\]\)\.push\((\{.*?\})\);</script>")


def _specs(fragment: str) -> list[dict[str, Any]]:
    return [json.loads(m) for m in SPEC.findall(fragment)]


def _array(b64: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype=dtype)


def _cone() -> trimesh.Trimesh:
    return trimesh.creation.cone(radius=40.0, height=120.0, sections=48)


def _chromium(tmp: Path, url: str, shot: Path, size: str = "800,600") -> list[str]:
    """Screenshot ``url`` offline; return the URLs the page itself asked the network for."""
    net = tmp / "net.json"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",      # software WebGL
             "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND",  # no network
             f"--user-data-dir={tmp / 'profile'}", f"--log-net-log={net}",
             f"--screenshot={shot}", f"--window-size={size}", "--virtual-time-budget=5000"]
    subprocess.run([str(CHROMIUM), *flags, url], capture_output=True, timeout=90, check=True)
    log = json.loads(net.read_text())
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    # the browser's own background requests have no origin; the page's have the file origin
    params = [e.get("params", {}) for e in log["events"] if e["type"] == start]
    return [p["url"] for p in params if "url" in p and p.get("initiator") != "not an origin"]


def _viewer_boxes(img: np.ndarray) -> list[tuple[slice, slice]]:
    """Bounding boxes of the large areas of the viewer's background colour, top to bottom."""
    bg = np.all(img == BACKGROUND, axis=2)
    labels, _ = ndimage.label(bg)
    boxes = [b for i, b in enumerate(ndimage.find_objects(labels), 1)
             if b is not None and (labels[b] == i).sum() > 20000]
    return sorted(boxes, key=lambda b: b[0].start)


def _middle(px: np.ndarray, fy: float, fx: float) -> np.ndarray:
    """The pixels within fy (rows) and fx (columns) of the box's size around its centre."""
    h, w = px.shape[:2]
    return px[int(h * (0.5 - fy)): int(h * (0.5 + fy)), int(w * (0.5 - fx)): int(w * (0.5 + fx))]


def _skin_fraction(px: np.ndarray) -> float:
    """Share of pixels in the mesh's default colour (#d2a08a, shaded): R > G > B."""
    r, g, b = (px[..., i].astype(int) for i in range(3))
    return float(((r > g + 10) & (g > b + 5) & (r > 60)).mean())


def test_fragment_carries_the_mesh_and_colours_exactly() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    mesh.apply_translation([5.0, -3.0, 80.0])
    colors = np.linspace(0.0, 1.0, 3 * len(mesh.vertices)).reshape(-1, 3)       # floats 0..1
    frag = viewer_html(mesh, colors, title="left <b> & 'limb'")
    (spec,) = _specs(frag)
    pos = _array(spec["positions"], "<f4").reshape(-1, 3).astype(np.float64)
    centre = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    assert np.allclose(pos + centre, mesh.vertices, atol=1e-4)
    assert spec["index_bits"] == 16
    assert np.array_equal(_array(spec["indices"], "<u2").reshape(-1, 3), mesh.faces)
    rgb = _array(spec["colors"], "u1").reshape(-1, 3)
    assert np.array_equal(rgb, np.round(colors * 255).astype(np.uint8))
    assert "left &lt;b&gt; &amp; &#x27;limb&#x27;" in frag and "<b> &" not in frag
    assert f'data-faces="{len(mesh.faces)}"' in frag and "reduced" not in frag


def test_large_mesh_is_reduced_and_keeps_its_colours() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=50.0)        # 20480 faces
    top = mesh.vertices[:, 2] > 0
    colors = np.where(top[:, None], [[200, 0, 0]], [[0, 0, 200]]).astype(np.uint8)
    (spec,) = _specs(viewer_html(mesh, colors, max_faces=3000))
    faces = _array(spec["indices"], "<u2").reshape(-1, 3)
    pos = _array(spec["positions"], "<f4").reshape(-1, 3)
    rgb = _array(spec["colors"], "u1").reshape(-1, 3)
    assert 1000 < len(faces) <= 3000 and len(rgb) == len(pos) and faces.max() < len(pos)
    assert np.allclose(np.linalg.norm(pos, axis=1), 50.0, atol=1.5)      # still the sphere
    clear = np.abs(pos[:, 2]) > 5.0
    assert np.array_equal(rgb[clear, 0] == 200, pos[clear, 2] > 0)        # red on top, blue below


def test_bad_input_is_refused() -> None:
    mesh = _cone()
    with pytest.raises(ValueError, match="vertex_colors"):
        viewer_html(mesh, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="faces"):
        viewer_html(trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)))


def test_values_to_colors_is_the_colour_map_with_grey_for_nan() -> None:
    rgb = values_to_colors(np.array([-2.0, 0.0, 2.0, 9.0, np.nan]), "coolwarm", -2.0, 2.0)
    assert rgb[0, 2] > 150 > rgb[0, 0] and rgb[2, 0] > 150 > rgb[2, 2]     # blue, red
    assert np.array_equal(rgb[3], rgb[2]) and np.array_equal(rgb[4], [140, 140, 140])


def test_page_holds_the_library_once_and_no_remote_address() -> None:
    page = viewer_page(viewer_html(_cone()) + viewer_html(trimesh.creation.icosphere()))
    assert page.count("var LimbscanThree=") == 1 and len(_specs(page)) == 2
    assert not re.search(r"<(script|link|img|iframe)[^>]*\b(src|href)=", page)
    urls = set(re.findall(r"https?://[^\s\"'<>)]+", page))
    assert urls <= {"http://www.w3.org/1999/xhtml"}       # an XML namespace name, never fetched
    assert len(viewer_library_html()) < 1_000_000


@needs_chromium
def test_two_viewers_render_offline_in_headless_chromium(tmp_path: Path) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    green = np.tile([[30, 170, 60]], (len(sphere.vertices), 1)).astype(np.uint8)
    page = tmp_path / "viewers.html"
    page.write_text(viewer_page(viewer_html(_cone(), title="cone", height_px=260)
                                + viewer_html(sphere, green, title="sphere", height_px=260)))
    shot = tmp_path / "shot.png"
    requests = _chromium(tmp_path, page.as_uri(), shot, "800,700")
    assert requests == []
    img = np.asarray(Image.open(shot).convert("RGB"))
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50                # not blank
    boxes = _viewer_boxes(img)
    assert len(boxes) == 2, boxes
    (top_rows, top_cols), (low_rows, low_cols) = boxes
    cone_px = img[top_rows, top_cols]
    assert 0.03 < _skin_fraction(cone_px) < 0.3                           # the cone, shaded
    assert _skin_fraction(_middle(cone_px, 0.25, 0.025)) > 0.8
    mid = _middle(img[low_rows, low_cols], 0.3, 0.12).astype(int)
    greenish = (mid[..., 1] > mid[..., 0] + 40) & (mid[..., 1] > mid[..., 2] + 30)
    assert greenish.mean() > 0.5                                          # the vertex colours


@needs_chromium
def test_net_log_sees_a_page_that_reaches_out(tmp_path: Path) -> None:
    # the check above can fail: a page asking for a remote script is caught
    page = tmp_path / "remote.html"
    page.write_text('<!DOCTYPE html><script src="https://cdn.example.org/three.min.js"></script>')
    assert _chromium(tmp_path, page.as_uri(), tmp_path / "shot.png") == [
        "https://cdn.example.org/three.min.js"]


@needs_chromium
def test_pipeline_report_shows_the_final_mesh_in_3d(tmp_path: Path) -> None:
    from limbscan.report import write_report
    from limbscan.scanfolder import ScanFolder

    scan = ScanFolder(tmp_path / "scan", tmp_path / "work")
    (tmp_path / "scan").mkdir()
    scan.create()
    bare = write_report(scan, None, "ci").read_text()                     # nothing meshed yet
    assert "LimbscanThree" not in bare and "no final mesh yet" in bare
    limb = trimesh.creation.cylinder(radius=45, height=160, sections=64)
    limb.apply_translation([0, 0, 80])
    limb.export(scan.result_file("limb.ply"))
    page = write_report(scan, None, "ci")
    text = page.read_text()
    assert text.count("var LimbscanThree=") == 1 and len(_specs(text)) == 1
    assert text.index('class="limbscan-viewer"') < text.index("final mesh from four sides")
    shot = tmp_path / "report.png"
    assert _chromium(tmp_path, page.as_uri(), shot, "1200,1400") == []
    img = np.asarray(Image.open(shot).convert("RGB"))
    boxes = _viewer_boxes(img)
    assert len(boxes) == 1, boxes
    view = img[boxes[0]]
    assert 0.03 < _skin_fraction(view) < 0.5 and _skin_fraction(_middle(view, 0.3, 0.05)) > 0.8


def test_compare_report_shows_the_deviation_in_3d() -> None:
    from limbscan.validation.accuracy import CompareOptions, compare_meshes
    from limbscan.validation.report import compare_html
    from limbscan.validation.thresholds import ACCURACY_THRESHOLDS

    ref = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    ref.apply_translation([0, 0, 60])
    test = ref.copy()
    d = np.linalg.norm(ref.vertices - [50.0, 0, 60], axis=1)
    test.vertices = ref.vertices + ref.vertex_normals * (1.5 * np.exp(-0.5 * (d / 8.0) ** 2))[:, None]
    comp = compare_meshes(test, ref, CompareOptions(align=False))
    page = compare_html(comp)
    assert page.count("var LimbscanThree=") == 1 and "linear-gradient" in page
    (spec,) = _specs(page)
    rgb = _array(spec["colors"], "u1").reshape(-1, 3).astype(int)
    lim = next(t.limit for t in ACCURACY_THRESHOLDS if t.key == "hausdorff_mm")   # as the heat-map
    assert np.array_equal(rgb, values_to_colors(comp.surface.test_signed_mm, "coolwarm", -lim, lim))
    bump, far = d < 3.0, d > 40.0
    assert (rgb[bump, 0] - rgb[bump, 2]).min() > 60                      # red on the bump
    calm = far & np.isfinite(comp.surface.test_signed_mm)
    assert calm.sum() > 100 and np.abs(rgb[calm, 0] - rgb[calm, 2]).max() < 30   # neutral elsewhere
