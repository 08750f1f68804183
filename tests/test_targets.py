"""``limbscan targets``: the printed geometry is exactly what the page states."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from limbscan.cli import main as cli_main
from limbscan.errors import InputError
from limbscan.markers.detect import MarkerDetector
from limbscan.targets import CharucoSpec, charuco_sheet, marker_sheet, parse_page, rasterise, write_drawing

SVG = "{http://www.w3.org/2000/svg}"


def test_svg_marker_sheet_geometry(tmp_path: Path) -> None:
    out = tmp_path / "sheet.svg"
    write_drawing(marker_sheet("DICT_4X4_50", 12, 25.0, 0, parse_page("A4")), out)
    text = out.read_text()
    root = ET.fromstring(text)
    assert root.get("width") == "210mm" and root.get("height") == "297mm"
    assert root.get("viewBox") == "0 0 210 297"
    rects = np.array([[float(r.get(k, 0)) for k in ("x", "y", "width", "height")]
                      for r in root.iter(f"{SVG}rect") if r.get("fill") == "black"])
    markers = re.findall(r"marker (\d+): x=([\d.]+) y=([\d.]+) side=([\d.]+) mm", text)
    assert [int(m[0]) for m in markers] == list(range(12))
    for _, xs, ys, sides in markers:
        x, y, side = float(xs), float(ys), float(sides)
        assert side == pytest.approx(25.0)
        inside = rects[(rects[:, 0] >= x - 1e-6) & (rects[:, 0] < x + side) &
                       (rects[:, 1] >= y - 1e-6) & (rects[:, 1] < y + side)]
        # the black square's outline: the rectangles of the marker span exactly its side
        assert inside[:, 0].min() == pytest.approx(x, abs=1e-3)
        assert (inside[:, 0] + inside[:, 2]).max() == pytest.approx(x + 25.0, abs=1e-3)
        assert (inside[:, 1] + inside[:, 3]).max() == pytest.approx(y + 25.0, abs=1e-3)
    ticks = [(float(ln.get("x1", 0)), float(ln.get("y1", 0)) - float(ln.get("y2", 0)))
             for ln in root.iter(f"{SVG}line")]
    major = sorted(x for x, length in ticks if length == pytest.approx(4.0))
    assert major[-1] - major[0] == pytest.approx(50.0)
    assert "measure 50 mm" in text and "set markers.size_mm" in text


def test_rasterised_markers_have_the_stated_size() -> None:
    dpi = 300.0
    img = rasterise(marker_sheet("DICT_4X4_50", 8, 20.0), dpi)
    assert abs(img.shape[0] - 297 / 25.4 * dpi) < 1 and abs(img.shape[1] - 210 / 25.4 * dpi) < 1
    res = MarkerDetector("DICT_4X4_50").detect(img)
    assert sorted(res.tags) == list(range(8))
    expected = 20.0 / 25.4 * dpi
    for quad in res.tags.values():
        sides = np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1)
        assert np.all(np.abs(sides - expected) < 1.0)


def test_pdf_page_size(tmp_path: Path) -> None:
    out = tmp_path / "sheet.pdf"
    write_drawing(marker_sheet(page=parse_page("A3")), out)
    data = out.read_bytes()
    assert data.startswith(b"%PDF")
    box = [float(v) for v in re.search(rb"/MediaBox \[\s*([\d.\s]+)\]", data).group(1).split()]  # type: ignore[union-attr]
    assert box[2] == pytest.approx(297 / 25.4 * 72, abs=0.01)
    assert box[3] == pytest.approx(420 / 25.4 * 72, abs=0.01)


def test_charuco_board_squares_have_the_stated_size(tmp_path: Path) -> None:
    spec = CharucoSpec(7, 5, 30.0, 22.0, "DICT_5X5_100")
    dpi = 200.0
    img = rasterise(charuco_sheet(spec, parse_page("A4", landscape=True)), dpi)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(spec.board()).detectBoard(img)
    assert ids is not None and len(ids) == 6 * 4
    pts = dict(zip(ids.ravel().tolist(), corners.reshape(-1, 2), strict=True))
    step = np.linalg.norm(pts[1] - pts[0])  # neighbouring inner corners along x
    assert step == pytest.approx(30.0 / 25.4 * dpi, abs=0.5)
    # the command line's way to the same board
    assert cli_main(["targets", "charuco", "--out", str(tmp_path / "b.svg"), "--squares", "7x5",
                     "--square-mm", "30", "--marker-mm", "22"]) == 0


def test_target_errors() -> None:
    with pytest.raises(InputError, match="do not fit"):
        marker_sheet("DICT_4X4_50", 50, 40.0)
    with pytest.raises(InputError, match="do not exist in DICT_4X4_50"):
        marker_sheet("DICT_4X4_50", 60, 10.0)
    with pytest.raises(InputError, match="unknown page size"):
        parse_page("B7")
    with pytest.raises(InputError, match="smaller than the square"):
        CharucoSpec(marker_mm=30.0, square_mm=28.0).board()
