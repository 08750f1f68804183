"""The marker base: a printed plate with 32 ArUco markers in two rings and black lines.

The layout defines the project's marker frame exactly: markers lie in z = 0, the
centroid of their centres is the origin, and the lowest id (0) sits on +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from limbscan.errors import InputError
from limbscan.markers.dictionary import get_dictionary

PLATE_HALF_MM = 225.0
"""Half the side of the square plate."""
PLATE_Z_MM = -0.3
"""Height of the plate's paper surface (the markers are at z = 0, just above it)."""
PLATE_THICKNESS_MM = 12.0
INNER_RING_MM = 140.0
OUTER_RING_MM = 185.0
LINE_RADII_MM = (112.0, 210.0)
"""Black circles printed on the plate."""


@dataclass(frozen=True)
class MarkerLayout:
    dictionary: str
    size_mm: float
    ids: tuple[int, ...]
    centres: np.ndarray
    """(N, 2) marker centres (mm)."""
    angles: np.ndarray
    """(N,) in-plane rotation of each marker (rad)."""

    def corners(self) -> dict[int, np.ndarray]:
        """Corners (4, 3) per id, in ArUco order TL, TR, BR, BL (seen from +z, x right, y up)."""
        h = self.size_mm / 2.0
        local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
        out: dict[int, np.ndarray] = {}
        for mid, c, a in zip(self.ids, self.centres, self.angles, strict=True):
            rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            xy = local @ rot.T + c
            out[mid] = np.column_stack([xy, np.zeros(4)])
        return out

    def to_json(self) -> dict[str, object]:
        return {"dictionary": self.dictionary, "size_mm": self.size_mm,
                "markers": {str(k): v.tolist() for k, v in self.corners().items()}}


def layout(dictionary: str = "DICT_4X4_50", size_mm: float = 20.0, count: int = 32) -> MarkerLayout:
    """Two concentric rings of ``count / 2`` markers, interleaved; id 0 on +x."""
    d = get_dictionary(dictionary)
    n_ids = int(d.bytesList.shape[0])
    if n_ids < count:
        raise InputError(f"dictionary {dictionary} has only {n_ids} markers, {count} are needed",
                         "use a dictionary with at least 32 markers, e.g. DICT_4X4_50")
    half = count // 2
    step = 2 * math.pi / half
    inner = [(INNER_RING_MM * math.cos(k * step), INNER_RING_MM * math.sin(k * step), k * step)
             for k in range(half)]
    outer = [(OUTER_RING_MM * math.cos((k + 0.5) * step), OUTER_RING_MM * math.sin((k + 0.5) * step),
              (k + 0.5) * step) for k in range(count - half)]
    rows = np.array(inner + outer)
    return MarkerLayout(dictionary=dictionary, size_mm=size_mm, ids=tuple(range(count)),
                        centres=rows[:, :2], angles=rows[:, 2] + math.pi / 2)


def quiet_zone_mm(size_mm: float, bits: int) -> float:
    """Width of the white margin around each marker: one module."""
    return size_mm / (bits + 2)


def marker_image(layout_: MarkerLayout, marker_id: int, cell_px: int = 48) -> tuple[np.ndarray, float]:
    """The printed marker with a one-module white quiet zone, and its side in mm."""
    d = get_dictionary(layout_.dictionary)
    bits = int(d.markerSize)
    img = cv2.aruco.generateImageMarker(d, marker_id, (bits + 2) * cell_px, borderBits=1)
    img = cv2.copyMakeBorder(img, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)
    side_mm = layout_.size_mm * (bits + 4) / (bits + 2)
    return img, side_mm


def plate_texture(rng: np.random.Generator, size_px: int) -> np.ndarray:
    """Off-white printed plate with faint paper grain and black lines (circles, radial ticks,
    a frame), in plate coordinates (row 0 at y = +PLATE_HALF_MM, column 0 at x = -PLATE_HALF_MM)."""
    from limbscan.synth.texture import band_noise

    px_per_mm = size_px / (2 * PLATE_HALF_MM)
    grain = band_noise(rng, size_px, 0.8 * px_per_mm, 1)[..., 0]
    blot = band_noise(rng, size_px, 30 * px_per_mm, 1)[..., 0]
    base = 228.0 * (1.0 + 0.025 * grain + 0.02 * blot)
    img = np.repeat(base[..., None], 3, axis=-1)
    img *= np.array([1.0, 0.99, 0.96], np.float32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    shift = 4
    sc = px_per_mm * (1 << shift)
    centre = (round((size_px / 2 - 0.5) * (1 << shift)),) * 2

    def pt(x: float, y: float) -> tuple[int, int]:
        return (round((x + PLATE_HALF_MM) * sc - 0.5 * (1 << shift)),
                round((PLATE_HALF_MM - y) * sc - 0.5 * (1 << shift)))

    thick = max(1, round(1.6 * px_per_mm))
    for r in LINE_RADII_MM:
        cv2.circle(img, centre, round(r * sc), (20, 20, 20), thick, cv2.LINE_AA, shift)
    for k in range(24):
        a = 2 * math.pi * k / 24 + math.pi / 24
        r0, r1 = (200.0, 220.0) if k % 2 else (120.0, 128.0)
        cv2.line(img, pt(r0 * math.cos(a), r0 * math.sin(a)), pt(r1 * math.cos(a), r1 * math.sin(a)),
                 (20, 20, 20), thick, cv2.LINE_AA, shift)
    m = PLATE_HALF_MM - 4.0
    cv2.rectangle(img, pt(-m, m), pt(m, -m), (25, 25, 25), thick, cv2.LINE_AA, shift)
    return img
