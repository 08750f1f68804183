"""Print-ready targets at exact physical size, and simulated camera views of them.

A target is a :class:`Drawing` in millimetres (origin at the top-left of the page,
y down) made of filled rectangles, lines and text. It is written as SVG (exact
geometry: the page is ``width="Wmm"`` with a ``viewBox`` in millimetres) or as PDF
through matplotlib (the page is exactly W x H mm); :func:`rasterise` renders the same
figure to pixels at a given dpi, which the tests use to check the printed sizes.

Two targets: the marker sheet for the base (N ArUco markers of S mm with their ids
and a 50 mm check ruler) and a ChArUco calibration board for ``limbscan calibrate``.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal
from xml.sax.saxutils import escape

import cv2
import numpy as np

from limbscan.errors import InputError
from limbscan.fileio import write_bytes, write_text
from limbscan.markers.dictionary import get_dictionary

PAGES: dict[str, tuple[float, float]] = {"A4": (210.0, 297.0), "A3": (297.0, 420.0),
                                         "letter": (215.9, 279.4)}
RULER_MM = 50.0


@dataclass
class Drawing:
    """A page in millimetres (y down): black/grey rectangles, lines and text."""

    width_mm: float
    height_mm: float
    rects: list[tuple[float, float, float, float, str]] = field(default_factory=list)
    """(x, y, w, h, colour)."""
    lines: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    """(x1, y1, x2, y2, stroke width mm)."""
    texts: list[tuple[float, float, str, float, Literal["start", "middle"]]] = field(default_factory=list)
    """(x, baseline y, text, font size mm, anchor)."""
    markers: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    """Marker id -> (x, y, side) of its black square, for checks and documentation."""


def parse_page(page: str, landscape: bool = False) -> tuple[float, float]:
    """Page size (mm) from a name (A4, A3, letter) or ``WxH`` in millimetres."""
    if page in PAGES:
        w, h = PAGES[page]
    else:
        try:
            w, h = (float(v) for v in page.lower().split("x"))
        except ValueError as exc:
            raise InputError(f"unknown page size '{page}'",
                             f"use {', '.join(PAGES)} or WIDTHxHEIGHT in millimetres, e.g. 200x150") from exc
        if w <= 0 or h <= 0:
            raise InputError(f"page size '{page}' must be positive", "e.g. 200x150")
    return (max(w, h), min(w, h)) if landscape else (w, h)


def _marker_cells(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """The marker as a boolean grid of black cells, one black border cell included."""
    cells = dictionary.markerSize + 2
    img = cv2.aruco.generateImageMarker(dictionary, marker_id, cells, borderBits=1)
    return np.asarray(img < 128)


def _draw_marker(d: Drawing, dictionary: cv2.aruco.Dictionary, marker_id: int,
                 x: float, y: float, side: float) -> None:
    """Black cells of one marker as horizontal runs (fewer seams than one rect per cell)."""
    black = _marker_cells(dictionary, marker_id)
    n = black.shape[0]
    cell = side / n
    for r in range(n):
        c = 0
        while c < n:
            if black[r, c]:
                start = c
                while c < n and black[r, c]:
                    c += 1
                d.rects.append((x + start * cell, y + r * cell, (c - start) * cell, cell, "black"))
            else:
                c += 1
    d.markers[marker_id] = (x, y, side)


def _draw_ruler(d: Drawing, x: float, y: float) -> None:
    d.lines.append((x, y, x + RULER_MM, y, 0.25))
    for k in range(int(RULER_MM) + 1):
        length = 4.0 if k % 10 == 0 else (2.5 if k % 5 == 0 else 1.5)
        d.lines.append((x + k, y, x + k, y - length, 0.15))
        if k % 10 == 0:
            d.texts.append((x + k, y + 3.5, str(k), 2.5, "middle"))
    d.texts.append((x + RULER_MM + 3, y + 1.0, "mm", 2.5, "start"))


def marker_sheet(dictionary_name: str = "DICT_4X4_50", count: int = 32, size_mm: float = 20.0,
                 first_id: int = 0, page: tuple[float, float] = PAGES["A4"], margin_mm: float = 12.0,
                 ) -> Drawing:
    """N markers of ``size_mm`` (black square) in a grid, ids below, a 50 mm ruler."""
    dictionary = get_dictionary(dictionary_name)
    n_dict = int(dictionary.bytesList.shape[0])
    if count < 1 or first_id < 0 or first_id + count > n_dict:
        raise InputError(f"ids {first_id}..{first_id + count - 1} do not exist in {dictionary_name} "
                         f"(ids 0..{n_dict - 1})", "use fewer markers or a larger dictionary")
    if size_mm <= 0:
        raise InputError(f"marker size {size_mm} mm must be positive", "e.g. --size-mm 20")
    w, h = page
    d = Drawing(w, h)
    quiet = max(size_mm / (dictionary.markerSize + 2), 2.0)  # white margin of at least one cell
    pitch_x = size_mm + 2 * quiet
    pitch_y = size_mm + 2 * quiet + 4.0  # room for the id label
    header = 34.0
    cols = int((w - 2 * margin_mm) // pitch_x)
    rows = int((h - 2 * margin_mm - header) // pitch_y)
    if cols * rows < count:
        raise InputError(f"{count} markers of {size_mm} mm do not fit on a {w:g}x{h:g} mm page "
                         f"(room for {max(cols * rows, 0)})",
                         "use fewer markers (--count), smaller ones (--size-mm) or a larger --page")
    x0 = (w - cols * pitch_x) / 2
    title = f"limbscan marker sheet: {dictionary_name}, ids {first_id}-{first_id + count - 1}, " \
            f"marker side {size_mm:g} mm"
    d.texts.append((margin_mm, margin_mm + 3, title, 3.5, "start"))
    d.texts.append((margin_mm, margin_mm + 8.5,
                    "Print at 100 % (actual size, no 'fit to page'). Check with a ruler: the scale "
                    f"below must measure {RULER_MM:g} mm", 2.6, "start"))
    d.texts.append((margin_mm, margin_mm + 12.5,
                    f"and each black square {size_mm:g} mm. If it differs, set markers.size_mm in scan.yaml "
                    "to the measured side.", 2.6, "start"))
    _draw_ruler(d, margin_mm, margin_mm + 24)
    for k in range(count):
        r, c = divmod(k, cols)
        x = x0 + c * pitch_x + quiet
        y = margin_mm + header + r * pitch_y + quiet
        _draw_marker(d, dictionary, first_id + k, x, y, size_mm)
        d.texts.append((x + size_mm / 2, y + size_mm + quiet + 1.0, f"id {first_id + k}", 2.5, "middle"))
    return d


def marker_base(dictionary_name: str, centres_mm: dict[int, tuple[float, float]], size_mm: float,
                extent_mm: float) -> Drawing:
    """A square base of side ``extent_mm`` with markers centred at ``centres_mm`` (plane
    frame of :func:`plane_texture`: x right, y up, origin at the centre), axis-aligned."""
    dictionary = get_dictionary(dictionary_name)
    d = Drawing(extent_mm, extent_mm)
    for i, (x, y) in sorted(centres_mm.items()):
        _draw_marker(d, dictionary, i, extent_mm / 2 + x - size_mm / 2, extent_mm / 2 - y - size_mm / 2,
                     size_mm)
    return d


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: squares across x down, square and marker sides (mm), dictionary."""

    squares_x: int = 9
    squares_y: int = 6
    square_mm: float = 28.0
    marker_mm: float = 20.0
    dictionary: str = "DICT_5X5_100"

    def board(self) -> cv2.aruco.CharucoBoard:
        if self.marker_mm >= self.square_mm:
            raise InputError(f"marker side {self.marker_mm} mm must be smaller than the square "
                             f"{self.square_mm} mm", "e.g. --square-mm 28 --marker-mm 20")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm,
                                      get_dictionary(self.dictionary))

    def describe(self) -> str:
        return (f"--board charuco --squares {self.squares_x}x{self.squares_y} --square-mm {self.square_mm:g} "
                f"--marker-mm {self.marker_mm:g} --dictionary {self.dictionary}")


def charuco_sheet(spec: CharucoSpec, page: tuple[float, float] = (297.0, 210.0)) -> Drawing:
    """The ChArUco board centred on the page, with its parameters and a ruler."""
    board = spec.board()
    bw, bh = spec.squares_x * spec.square_mm, spec.squares_y * spec.square_mm
    w, h = page
    if bw > w - 10 or bh > h - 30:
        raise InputError(f"a {spec.squares_x}x{spec.squares_y} board of {spec.square_mm:g} mm squares "
                         f"({bw:g}x{bh:g} mm) does not fit on a {w:g}x{h:g} mm page",
                         "use smaller squares (--square-mm), fewer squares or a larger --page")
    d = Drawing(w, h)
    x0, y0 = (w - bw) / 2, max((h - bh) / 2, 22.0)
    dictionary = board.getDictionary()
    obj = np.asarray(board.getObjPoints())  # (n, 4, 3), board frame: x right, y down
    ids = np.asarray(board.getIds()).ravel()
    centres = obj.mean(axis=1)[:, :2]
    white = {(int(cx // spec.square_mm), int(cy // spec.square_mm)) for cx, cy in centres}
    for r in range(spec.squares_y):
        for c in range(spec.squares_x):
            if (c, r) not in white:
                d.rects.append((x0 + c * spec.square_mm, y0 + r * spec.square_mm,
                                spec.square_mm, spec.square_mm, "black"))
    for i, quad in zip(ids, obj, strict=True):
        _draw_marker(d, dictionary, int(i), x0 + quad[0, 0], y0 + quad[0, 1], spec.marker_mm)
    d.texts.append((x0, 8.0, "limbscan ChArUco calibration board: "
                    f"{spec.squares_x}x{spec.squares_y} squares of {spec.square_mm:g} mm, "
                    f"markers {spec.marker_mm:g} mm, {spec.dictionary}", 3.2, "start"))
    d.texts.append((x0, 13.0, "Print at 100 % and glue flat on a rigid board. Measure a square: it must "
                    f"be {spec.square_mm:g} mm (ruler: {RULER_MM:g} mm); otherwise pass the measured "
                    "value.", 2.5, "start"))
    d.texts.append((x0, 17.5, f"limbscan calibrate VIDEO_OR_FOLDER {spec.describe()}", 2.5, "start"))
    _draw_ruler(d, x0, h - 8.0)
    return d


# ---------------------------------------------------------------------------- writers
def to_svg(d: Drawing) -> str:
    """SVG at exact physical size (user units are millimetres)."""
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{d.width_mm:g}mm" '
           f'height="{d.height_mm:g}mm" viewBox="0 0 {d.width_mm:g} {d.height_mm:g}" '
           'shape-rendering="crispEdges">',
           f'<rect x="0" y="0" width="{d.width_mm:g}" height="{d.height_mm:g}" fill="white"/>']
    for i, (x, y, side) in sorted(d.markers.items()):
        out.append(f'<!-- marker {i}: x={x:.4f} y={y:.4f} side={side:.4f} mm -->')
    out += [f'<rect x="{x:.4f}" y="{y:.4f}" width="{w:.4f}" height="{h:.4f}" fill="{c}"/>'
            for x, y, w, h, c in d.rects]
    out += [f'<line x1="{a:.4f}" y1="{b:.4f}" x2="{c:.4f}" y2="{e:.4f}" stroke="black" '
            f'stroke-width="{s:g}"/>' for a, b, c, e, s in d.lines]
    out += [f'<text x="{x:.3f}" y="{y:.3f}" font-family="sans-serif" font-size="{s:g}" '
            f'text-anchor="{anchor}">{escape(t)}</text>' for x, y, t, s, anchor in d.texts]
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _figure(d: Drawing) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(d.width_mm / 25.4, d.height_mm / 25.4))
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_xlim(0, d.width_mm)
    ax.set_ylim(d.height_mm, 0)
    ax.set_axis_off()
    for x, y, w, h, colour in d.rects:
        ax.add_patch(Rectangle((x, y), w, h, facecolor=colour, edgecolor="none", linewidth=0))
    pt_per_mm = 72.0 / 25.4
    for x1, y1, x2, y2, s in d.lines:
        ax.plot([x1, x2], [y1, y2], color="black", linewidth=s * pt_per_mm, solid_capstyle="butt")
    for x, y, t, s, anchor in d.texts:
        ax.text(x, y, t, fontsize=s * pt_per_mm, ha="center" if anchor == "middle" else "left",
                va="baseline", family="sans-serif")
    return fig


def to_pdf(d: Drawing) -> bytes:
    """One-page PDF of exactly ``width_mm`` x ``height_mm``."""
    buf = io.BytesIO()
    _figure(d).savefig(buf, format="pdf")
    return buf.getvalue()


def rasterise(d: Drawing, dpi: float) -> np.ndarray:
    """The page rendered to a grey image at ``dpi`` (the PDF's figure, drawn by Agg)."""
    buf = io.BytesIO()
    _figure(d).savefig(buf, format="png", dpi=dpi)
    img = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_GRAYSCALE)
    return np.asarray(img)


def write_drawing(d: Drawing, path: Path) -> None:
    """Write ``d`` as SVG or PDF, chosen by the suffix of ``path``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".svg":
        write_text(path, to_svg(d))
    elif suffix == ".pdf":
        write_bytes(path, to_pdf(d))
    else:
        raise InputError(f"cannot write {path}: unknown format '{suffix}'", "name the output .pdf or .svg")


# ---------------------------------------------------------------------------- simulated views
def plane_texture(d: Drawing, px_per_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """A grey texture of the drawing's rectangles and the 3x3 map texture px -> plane mm.

    The plane frame has x right and y up (mm), its origin at the page centre, so the
    printed page lies in z = 0 seen from +z.
    """
    W, H = math.ceil(d.width_mm * px_per_mm), math.ceil(d.height_mm * px_per_mm)
    ss = 4
    big = np.full((H * ss, W * ss), 255, np.uint8)
    s = px_per_mm * ss
    for x, y, w, h, c in d.rects:
        x0, y0 = round(x * s), round(y * s)
        x1, y1 = round((x + w) * s), round((y + h) * s)
        big[y0:y1, x0:x1] = 0 if c == "black" else 128
    tex = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    # texture pixel (u, v) centre -> page mm ((u + 0.5) / p, (v + 0.5) / p) -> plane (x, -y)
    p = px_per_mm
    A = np.array([[1 / p, 0, 0.5 / p - d.width_mm / 2], [0, -1 / p, d.height_mm / 2 - 0.5 / p], [0, 0, 1]])
    return tex, A


def page_to_plane(d: Drawing, xy_page: np.ndarray) -> np.ndarray:
    """Page millimetres (y down) to the plane frame of :func:`plane_texture` (y up, centred)."""
    xy = np.asarray(xy_page, np.float64)
    return np.stack([xy[..., 0] - d.width_mm / 2, d.height_mm / 2 - xy[..., 1]], axis=-1)


def render_view(texture: np.ndarray, texture_to_plane: np.ndarray, K: np.ndarray, R: np.ndarray,
                t: np.ndarray, width: int, height: int, supersample: int = 3,
                background: int = 90) -> np.ndarray:
    """A pinhole camera's view (x_cam = R X + t) of a planar texture lying in z = 0.

    Rendered at ``supersample`` times the resolution and area-averaged down, with the
    intrinsics adjusted so that pixel centres follow OpenCV's convention.
    """
    f = supersample
    S = np.array([[f, 0, (f - 1) / 2], [0, f, (f - 1) / 2], [0, 0, 1.0]])
    H = S @ K @ np.column_stack([R[:, 0], R[:, 1], np.asarray(t).ravel()]) @ texture_to_plane
    big = cv2.warpPerspective(texture, H, (width * f, height * f), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=background)
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)
