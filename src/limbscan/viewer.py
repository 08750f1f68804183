"""An interactive 3D mesh viewer for the HTML reports, offline in a single file.

The page embeds three.js (a tree-shaken bundle of three 0.187.0 and its OrbitControls,
vendored in ``limbscan/assets/``, see its README) once, :func:`viewer_library_html`, and
any number of viewers, :func:`viewer_html`: a ``<div>`` and a classic inline script that
queues the mesh (base64 Float32 positions, Uint16/Uint32 indices, optional Uint8 sRGB
vertex colours) for the library, so the library may come before or after the viewers.
Nothing is fetched at run time; pages open from ``file://`` without a network.

Drag to rotate, scroll to zoom, right-drag to pan, double-click to go back to the first
view. Meshes above ``max_faces`` are reduced (quadric decimation, colours from the
nearest original vertex).
"""

from __future__ import annotations

import base64
import html
import itertools
import json
from functools import cache
from importlib.resources import files

import numpy as np
import trimesh

ASSETS = ("three-viewer.min.js", "viewer.js")
"""The vendored three.js bundle and the viewer's own script, in page order."""

NAN_COLOR = (0.55, 0.55, 0.55)
"""Colour of vertices without a value (as in the heat-map pictures)."""

_ids = itertools.count(1)


@cache
def _asset(name: str) -> str:
    text = files("limbscan").joinpath("assets", name).read_text(encoding="utf-8")
    if "</script" in text.lower():
        raise ValueError(f"asset {name} cannot be inlined: it contains '</script'")
    return text


def viewer_library_html() -> str:
    """The ``<script>`` elements of the viewer (three.js and the mount code, ~560 kB);
    include them once per page that holds viewers."""
    style = ("<style>.limbscan-viewer{margin:.5em 0}.limbscan-viewer-canvas{width:100%;height:520px;"
             "box-sizing:border-box;border:1px solid #ccc;cursor:grab;touch-action:none}"
             ".limbscan-viewer p{margin:.2em 0;color:#555;font-size:90%}"
             ".limbscan-viewer-error{color:#a40!important}</style>")
    return style + "".join(f"<script>{_asset(name)}</script>" for name in ASSETS)


def reduce_mesh(mesh: trimesh.Trimesh, vertex_colors: np.ndarray | None, max_faces: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices, faces and vertex colours of ``mesh``, reduced to ``max_faces`` faces if
    it has more (open3d's quadric decimation; colours from the nearest original vertex)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) <= max_faces:
        return v, f, vertex_colors
    import open3d as o3d
    from scipy.spatial import cKDTree

    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v),
                                   o3d.utility.Vector3iVector(f.astype(np.int32)))
    small = om.simplify_quadric_decimation(int(max_faces))
    sv = np.asarray(small.vertices, dtype=np.float64)
    sf = np.asarray(small.triangles, dtype=np.int64)
    if vertex_colors is None:
        return sv, sf, None
    _, idx = cKDTree(v).query(sv)
    return sv, sf, np.asarray(vertex_colors)[idx]


def values_to_colors(values: np.ndarray, cmap: str = "coolwarm", vmin: float = -1.0,
                     vmax: float = 1.0) -> np.ndarray:
    """Per-vertex RGB (uint8, sRGB) of ``values`` in a matplotlib colour map over
    [vmin, vmax]; NaN is :data:`NAN_COLOR`."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize

    values = np.asarray(values, dtype=np.float64)
    norm = Normalize(vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-9)
    rgb = colormaps[cmap](norm(np.nan_to_num(values)))[:, :3]
    rgb[~np.isfinite(values)] = NAN_COLOR
    return np.round(rgb * 255).astype(np.uint8)


def colorbar_html(cmap: str, vmin: float, vmax: float, label: str) -> str:
    """A CSS colour bar of ``cmap`` from ``vmin`` to ``vmax`` for a viewer's caption."""
    from matplotlib import colormaps

    stops = ",".join("#{:02x}{:02x}{:02x}".format(*(round(255 * c) for c in colormaps[cmap](x)[:3]))
                     for x in np.linspace(0.0, 1.0, 11))
    return (f'<p>{html.escape(label)}: {vmin:g} <span style="display:inline-block;width:240px;'
            f'height:12px;vertical-align:middle;background:linear-gradient(to right,{stops})">'
            f"</span> {vmax:g}</p>")


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def viewer_html(mesh: trimesh.Trimesh, vertex_colors: np.ndarray | None = None, title: str = "",
                max_faces: int = 60000, *, caption: str = "", height_px: int = 520,
                color: str = "#d2a08a", background: str = "#f4f4f4",
                up: tuple[float, float, float] = (0.0, 0.0, 1.0),
                view: tuple[float, float, float] = (0.0, -1.0, 0.35)) -> str:
    """An HTML fragment showing ``mesh`` in an interactive 3D view.

    ``vertex_colors`` (N x 3 or N x 4, uint8 0-255 or float 0-1, sRGB) colour the vertices;
    without them the mesh is ``color``. ``up`` is the screen-up axis (the limb axis, z, of
    the axial frame) and ``view`` the direction from the mesh to the first camera.
    ``caption`` is trusted HTML shown under the view (e.g. :func:`colorbar_html`). The page
    must also hold :func:`viewer_library_html` once."""
    if len(mesh.faces) == 0:
        raise ValueError("viewer_html needs a mesh with faces")
    colors = None
    if vertex_colors is not None:
        colors = np.asarray(vertex_colors)
        if colors.ndim != 2 or colors.shape[0] != len(mesh.vertices) or colors.shape[1] not in (3, 4):
            raise ValueError(f"vertex_colors must be {len(mesh.vertices)} x 3 (or x 4), "
                             f"not {colors.shape}")
        colors = colors[:, :3]
        if colors.dtype != np.uint8:
            colors = np.round(np.clip(colors.astype(np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    v, f, colors = reduce_mesh(mesh, colors, max_faces)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2        # float32 keeps sub-micron detail
    index_bits = 16 if len(v) < 65536 else 32
    spec = {
        "id": f"limbscan-viewer-{next(_ids)}",
        "positions": _b64((v - centre).astype("<f4")),
        "indices": _b64(f.astype("<u2" if index_bits == 16 else "<u4")),
        "index_bits": index_bits,
        "colors": _b64(colors.astype(np.uint8)) if colors is not None else None,
        "color": color, "background": background, "up": list(up), "view": list(view),
    }
    # json of base64 and plain strings: no '<' except from the caller's colours, escaped anyway
    data = json.dumps(spec, separators=(",", ":")).replace("<", "\\u003c")
    head = f"<p><b>{html.escape(title)}</b></p>" if title else ""
    reduced = f" (reduced from {len(mesh.faces)})" if len(f) < len(mesh.faces) else ""
    note = (f"<p>{len(f)} triangles{reduced} · drag to rotate, scroll to zoom, right-drag to pan, "
            "double-click to reset</p>")
    return (f'<div class="limbscan-viewer" id="{spec["id"]}" data-faces="{len(f)}">{head}'
            f'<div class="limbscan-viewer-canvas" style="height:{int(height_px)}px"></div>'
            f"{caption}{note}<noscript><p>The 3D view needs JavaScript.</p></noscript></div>"
            f"<script>(window.limbscanViewers=window.limbscanViewers||[]).push({data});</script>")


def viewer_page(body: str, title: str = "limbscan 3D view") -> str:
    """A complete HTML page around viewer fragments (with the library)."""
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{html.escape(title)}</title></head><body style='margin:0;font-family:sans-serif'>"
            f"{body}{viewer_library_html()}</body></html>")
