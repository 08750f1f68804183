"""The HTML scan report: one self-contained page (images embedded as data URIs).

Sections: input summary, frame selection, selected frames with mask overlays,
marker map and camera trajectory, the final mesh in an interactive 3D view (three.js,
inlined: works offline) and rendered from four sides,
perimeter profile and volume, per-stage timings, and every warning with advice.
The report is built from whatever the stages have written, so it also documents
a run that stopped early. Every user-supplied string is HTML-escaped.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from limbscan.fileio import read_json_dict, write_text
from limbscan.inputs import ScanInput
from limbscan.scanfolder import STAGE_FOLDERS, ScanFolder
from limbscan.viewer import reduce_mesh, viewer_html, viewer_library_html

if TYPE_CHECKING:
    import trimesh

log = logging.getLogger(__name__)

VIEWER_FACES = 60000
"""Triangles of the final mesh in the report's 3D view (more are reduced)."""

SECTIONS = ("input", "frames", "masks", "markers", "acquisition", "mesh", "measurements", "timings",
            "warnings")


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _img_tag(data: bytes, mime: str, alt: str) -> str:
    b64 = base64.b64encode(data).decode("ascii")
    return f'<img alt="{_esc(alt)}" src="data:{mime};base64,{b64}">'


def _file_img(path: Path, alt: str) -> str:
    if not path.is_file():
        return f'<p class="missing">{_esc(alt)}: not produced</p>'
    mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
    return _img_tag(path.read_bytes(), mime, alt)


def _fig_img(fig: Any, alt: str) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return _img_tag(buf.getvalue(), "image/png", alt)


def _read(path: Path) -> dict[str, Any]:
    return read_json_dict(path) or {}


def _frames_strip(scan: ScanFolder, with_masks: bool, n: int = 6) -> str:
    import cv2

    frames = scan.frame_paths()
    if not frames:
        return '<p class="missing">no frames selected yet</p>'
    picks = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(n, len(frames)))]
    tiles = []
    for f in picks:
        img = cv2.imread(str(f))
        if img is None:
            continue
        mask_path = scan.mask_path(f)
        if with_masks and mask_path.is_file():
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mask is not None and mask.shape == img.shape[:2]:
                tint = img.copy()
                tint[mask == 0] = (tint[mask == 0] * 0.35).astype(np.uint8)
                contours, _ = cv2.findContours((mask > 127).astype(np.uint8), cv2.RETR_EXTERNAL,
                                               cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(tint, contours, -1, (0, 255, 0), max(1, img.shape[1] // 300))
                img = tint
        scale = 240 / img.shape[0]
        img = cv2.resize(img, (int(img.shape[1] * scale), 240), interpolation=cv2.INTER_AREA)
        tiles.append(img)
    if not tiles:
        return '<p class="missing">frames unreadable</p>'
    strip = np.concatenate(tiles, axis=1)
    ok, buf = cv2.imencode(".jpg", strip, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return _img_tag(buf.tobytes(), "image/jpeg", "selected frames with mask overlay") if ok else ""


def _mesh_section(mesh_path: Path) -> str:
    """The final mesh: an interactive 3D view and renders from four sides."""
    if not mesh_path.is_file():
        return '<p class="missing">no final mesh yet</p>'
    import trimesh

    mesh = cast(trimesh.Trimesh, trimesh.load(mesh_path, force="mesh"))
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return '<p class="missing">the final mesh holds no triangles</p>'
    v, f, _ = reduce_mesh(mesh, None, VIEWER_FACES)      # once, for the view and the renders
    small = trimesh.Trimesh(v, f, process=False)
    reduced = f" (reduced from {len(mesh.faces)} triangles)" if len(f) < len(mesh.faces) else ""
    return (viewer_html(small, title=f"interactive 3D view (limb axis up){reduced}")
            + _mesh_renders(small))


def _mesh_renders(mesh: trimesh.Trimesh) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if len(mesh.faces) > 12000:
        import open3d as o3d

        o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                       o3d.utility.Vector3iVector(mesh.faces))
        o3 = o3.simplify_quadric_decimation(12000)
        mesh = trimesh.Trimesh(np.asarray(o3.vertices), np.asarray(o3.triangles), process=False)
    faces, normals = mesh.faces, mesh.face_normals
    tris = mesh.vertices[faces]
    fig = plt.figure(figsize=(14, 4.5))
    lo, hi = mesh.bounds
    centre, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2
    for k, (azim, name) in enumerate([(0, "front"), (90, "side"), (180, "back"), (270, "side")]):
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        light = np.array([np.cos(np.radians(azim + 30)), np.sin(np.radians(azim + 30)), 0.5])
        light /= np.linalg.norm(light)
        shade = 0.2 + 0.8 * np.clip(normals @ light, 0.0, 1.0)
        colors = np.column_stack([0.80 * shade, 0.55 * shade, 0.45 * shade, np.ones_like(shade)])
        ax.add_collection3d(Poly3DCollection(tris, facecolors=colors, edgecolor="none"))
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - half, c + half)
        ax.view_init(elev=10, azim=azim)
        ax.set_box_aspect((1, 1, 1), zoom=1.5)
        ax.set_axis_off()
        ax.set_title(f"{name} ({azim}°)", fontsize=9)
    return _fig_img(fig, "final mesh from four sides")


def _perimeter_plot(meas: dict[str, Any]) -> str:
    slices = meas.get("slices") or []
    if not slices:
        return ""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = [s.get("height_mm", 0.0) for s in slices]
    p = [s.get("perimeter_mm", 0.0) for s in slices]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(p, h, "o-")
    ax.set_xlabel("perimeter (mm)")
    ax.set_ylabel("height (mm)")
    ax.grid(alpha=0.3)
    ax.set_title("axial perimeters")
    return _fig_img(fig, "perimeter profile")


def _levels_html(meas: dict[str, Any]) -> str:
    """The standard levels' table, the residual limb length and the shape class."""
    levels = meas.get("levels") or []
    if not levels:
        return ""
    keys = (("from_distal_mm", 1), ("perimeter_mm", 1), ("area_mm2", 0), ("width_ml_mm", 1),
            ("width_ap_mm", 1))
    rows = "".join(f"<tr><td>{_esc(lv.get('name', ''))}</td>"
                   + "".join(f"<td>{_esc(round(float(lv.get(k, 0)), n))}</td>" for k, n in keys) + "</tr>"
                   for lv in levels)
    length = meas.get("residual_limb_length_mm")
    summary = (f"<p>residual limb length <b>{_esc(round(float(length), 1))} mm</b> (from "
               f"{_esc(meas.get('residual_limb_length_from', ''))}), shape "
               f"<b>{_esc(meas.get('shape_class', ''))}</b></p>" if length is not None else "")
    return ("<h3>Standard levels</h3>" + summary
            + "<table><tr><th>level</th><th>from the distal end (mm)</th><th>perimeter (mm)</th>"
              "<th>area (mm²)</th><th>ML width (mm)</th><th>AP width (mm)</th></tr>" + rows + "</table>")


def _acquisition_html(scan: ScanFolder, scan_input: ScanInput | None, preset: str) -> str:
    """``limbscan check``'s verdict from the run's own frames and marker poses."""
    try:
        from limbscan.check import work_section
        from limbscan.check.plot import plot_check
        from limbscan.config import build_config

        config = build_config(preset, scan_input.info.config if scan_input else None) if preset else None
        section = work_section(scan, config)
        if section is None:
            return '<p class="missing">not available</p>'
        verdict = str(section.get("verdict", ""))
        notes = [*section.get("reasons", []), *section.get("advice", [])]
        items = "".join(f"<li>{_esc(t)}</li>" for t in notes)
        return (f'<p class="{"pass" if verdict == "OK" else "fail"}"><b>{_esc(verdict)}</b></p>'
                + (f"<ul>{items}</ul>" if items else "")
                + _img_tag(plot_check(section), "image/png", "view coverage"))
    except Exception as exc:  # the report never fails a run
        log.warning("report: acquisition section left out: %s", exc)
        return '<p class="missing">not available</p>'


def _timing_bars(timings: dict[str, Any]) -> str:
    stages = timings.get("stages") or {}
    if not stages:
        return '<p class="missing">no timings yet</p>'
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(stages)
    secs = [float(stages[n].get("seconds", 0.0)) for n in names]
    fig, ax = plt.subplots(figsize=(6, 0.4 * len(names) + 1))
    ax.barh(names[::-1], secs[::-1], color="#4a7bb7")
    ax.set_xlabel("wall time (s)")
    ax.grid(axis="x", alpha=0.3)
    return _fig_img(fig, "per-stage wall time")


def collect_warnings(scan: ScanFolder, current: Collection[str] = tuple(STAGE_FOLDERS)
                     ) -> list[tuple[str, str, str]]:
    """(stage, message, advice) from the reports of the ``current`` stages plus checks of
    the figures."""
    out: list[tuple[str, str, str]] = []
    for stage in STAGE_FOLDERS:
        rep = _report(scan, stage, current)
        for w in rep.get("warnings", []) or []:
            if isinstance(w, dict):
                out.append((stage, str(w.get("message", "")), str(w.get("advice", ""))))
            else:
                out.append((stage, str(w), ""))
    markers = _report(scan, "markers", current)
    rms = markers.get("overall_rms_px", markers.get("rms_px"))
    if isinstance(rms, int | float) and rms > 1.0:
        out.append(("markers", f"marker reprojection RMS is {rms:.2f} px (above 1 px)",
                    "check camera.yaml (recalibrate with 'limbscan calibrate') and that the "
                    "markers are flat and printed at the stated size"))
    sfm = _report(scan, "sfm", current)
    frac = sfm.get("registered_fraction")
    if isinstance(frac, int | float) and frac < 0.95:
        out.append(("sfm", f"only {frac:.0%} of the frames were registered",
                    "film all three rings (low, eye level, high) slowly with overlap"))
    return out


def _report(scan: ScanFolder, stage: str, current: Collection[str]) -> dict[str, Any]:
    return (scan.load_report(stage) or {}) if stage in current else {}


def write_report(scan: ScanFolder, scan_input: ScanInput | None = None, preset: str = "",
                 states: dict[str, str] | None = None) -> Path:
    """Write ``report/report.html`` for the scan and return its path.

    ``states`` (the runner's: stage -> current / stale / missing) limits the page to the
    stages whose outputs are current; the others are listed as stale, so no figure of an
    earlier configuration or upstream appears as this run's."""
    current = [n for n in STAGE_FOLDERS if (states or {}).get(n, "current") == "current"]
    stale = [n for n in STAGE_FOLDERS if (states or {}).get(n) == "stale"]
    frames_rep = _report(scan, "frames", current)
    masks_rep = _report(scan, "masks", current)
    markers_rep = _report(scan, "markers", current)
    meas = (scan.load_measurements() or {}) if "measure" in current else {}
    timings = _read(scan.timings_file)
    parts: list[str] = []
    if stale:
        parts.append('<section id="stale"><h2>Not current</h2><p class="stale">The outputs of '
                     f"{_esc(', '.join(stale))} are from an earlier configuration, input or "
                     "run, or damaged; they are not shown. Run the pipeline again to bring "
                     "them up to date.</p></section>")

    rows = [("scan folder", scan.input_dir), ("work folder", scan.work_dir), ("preset", preset)]
    if scan_input is not None:
        cam = scan_input.camera
        rows += [("input", f"{scan_input.kind}: {', '.join(p.name for p in scan_input.media[:5])}"
                           + (" ..." if len(scan_input.media) > 5 else "")),
                 ("camera", f"{cam.model} {cam.width}x{cam.height} fx={cam.fx:.1f} fy={cam.fy:.1f}"),
                 ("markers", f"{scan_input.info.markers.dictionary}, {scan_input.info.markers.size_mm} mm"),
                 ("limb", scan_input.info.limb)]
    parts.append('<section id="input"><h2>Input</h2><table>' + "".join(
        f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in rows) + "</table></section>")

    n_sel = frames_rep.get("selected", "")
    n_dec = frames_rep.get("decoded", "")
    parts.append('<section id="frames"><h2>Frame selection</h2>'
                 f"<p>selected frames: {_esc(n_sel)} of {_esc(n_dec)} decoded</p>"
                 + (_file_img(scan.frames_plot, "sharpness over time") if "frames" in current
                    else '<p class="missing">not current</p>')
                 + "</section>")
    parts.append('<section id="masks"><h2>Selected frames and masks</h2>'
                 + (_frames_strip(scan, "masks" in current) if "frames" in current else "")
                 + (f"<p>flagged masks: {_esc(len(masks_rep.get('flagged', [])))}</p>"
                    if masks_rep else "") + "</section>")
    n_extra = markers_rep.get("marker_frames", {}).get("used")
    extra_note = f" (and {_esc(n_extra)} further video frames for the map alone)" if n_extra else ""
    parts.append('<section id="markers"><h2>Marker map and camera trajectory</h2>'
                 + (f"<p>{_esc(len(markers_rep.get('tags_mapped', [])))} tags mapped, "
                    f"{_esc(markers_rep.get('frames_used', ''))} frames used{extra_note}, corner RMS "
                    f"{_esc(round(float(markers_rep.get('overall_rms_px', 0.0)), 3))} px, planarity "
                    f"RMS {_esc(round(float(markers_rep.get('planarity_rms_mm', 0.0)), 3))} mm</p>"
                    if markers_rep else "")
                 + (_file_img(scan.markers_plot, "marker map") if "markers" in current
                    else '<p class="missing">not current</p>')
                 + "</section>")
    parts.append('<section id="acquisition"><h2>Acquisition</h2>'
                 + (_acquisition_html(scan, scan_input, preset) if {"frames", "markers"} <= set(current)
                    else '<p class="missing">not current</p>') + "</section>")
    mesh_html = _mesh_section(scan.result_file("limb.ply"))
    parts.append(f'<section id="mesh"><h2>Final mesh</h2>{mesh_html}</section>')
    if meas:
        table = "".join(
            f"<tr><td>{_esc(round(s.get('height_mm', 0), 1))}</td>"
            f"<td>{_esc(round(s.get('perimeter_mm', 0), 1))}</td>"
            f"<td>{_esc(round(s.get('area_mm2', 0), 0))}</td></tr>" for s in meas.get("slices", []))
        parts.append('<section id="measurements"><h2>Volume and perimeters</h2>'
                     f"<p>ROI volume <b>{_esc(round(meas.get('volume_ml', 0.0), 1))} mL</b>, "
                     f"surface {_esc(round(meas.get('surface_area_cm2', 0.0), 1))} cm², "
                     f"ROI length {_esc(round(meas.get('roi_length_mm', 0.0), 1))} mm</p>"
                     + _perimeter_plot(meas)
                     + "<table><tr><th>height (mm)</th><th>perimeter (mm)</th><th>area (mm²)</th></tr>"
                     + table + "</table>" + _levels_html(meas) + "</section>")
    else:
        parts.append('<section id="measurements"><h2>Volume and perimeters</h2>'
                     '<p class="missing">not measured yet</p></section>')
    parts.append('<section id="timings"><h2>Timings</h2>' + _timing_bars(timings)
                 + f"<p>total {_esc(timings.get('total_seconds', ''))} s, peak memory "
                   f"{_esc(timings.get('peak_mb', ''))} MB</p></section>")
    warnings = collect_warnings(scan, current)
    items = "".join(f"<li><b>{_esc(s)}</b>: {_esc(m)}" + (f" — <i>{_esc(a)}</i>" if a else "")
                    + "</li>" for s, m, a in warnings)
    parts.append('<section id="warnings"><h2>Warnings</h2>'
                 + (f"<ul>{items}</ul>" if items else "<p>none</p>") + "</section>")

    title = f"limbscan report: {scan.input_dir.name}"
    page = ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{_esc(title)}</title><style>"
            "body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}"
            "img{max-width:100%;border:1px solid #ccc}th{text-align:left;padding-right:1em}"
            "section{margin-bottom:2em}.missing{color:#888}.stale{color:#a40}</style></head><body>"
            f"<h1>{_esc(title)}</h1>" + "".join(parts)
            + f"<script type='application/json' id='limbscan-data'>"
              f"{_esc(json.dumps({'sections': list(SECTIONS), 'warnings': len(warnings)}))}"
              "</script>" + (viewer_library_html() if 'class="limbscan-viewer"' in mesh_html else "")
            + "</body></html>")
    write_text(scan.report_html, page)
    return scan.report_html
