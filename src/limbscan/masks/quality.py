"""Checks of stage B's masks: IoU, frames far from their neighbours, the contact sheet."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan.config import MasksConfig
from limbscan.fileio import write_image


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two binary masks (1.0 when both are empty)."""
    a, b = a > 0, b > 0
    union = int(np.count_nonzero(a | b))
    return 1.0 if union == 0 else int(np.count_nonzero(a & b)) / union


def flag_outliers(fractions: Sequence[float], ratio: float, half: int = 3) -> list[bool]:
    """Frames whose foreground fraction is far from the median of their neighbours."""
    f = np.asarray(fractions, float)
    out = []
    for i in range(len(f)):
        nb = np.concatenate([f[max(0, i - half):i], f[i + 1:i + 1 + half]])
        if len(nb) == 0:
            out.append(False)
            continue
        med = float(np.median(nb))
        out.append(bool(med > 0 and abs(f[i] - med) > ratio * med))
    return out


def contact_sheet(path: Path, frames: Sequence[Path], masks: Sequence[np.ndarray],
                  labels: Sequence[str], cols: int = 6, tile_w: int = 240) -> None:
    """A grid of frames with their masks overlaid (object tinted, ignored area darkened)."""
    n = len(frames)
    if n == 0:
        return
    pick = np.unique(np.linspace(0, n - 1, min(n, 24)).round().astype(int))
    tiles = []
    for i in pick:
        img = cv2.imread(str(frames[i]), cv2.IMREAD_COLOR)
        if img is None:
            continue
        h, w = img.shape[:2]
        th = round(tile_w * h / w)
        img = cv2.resize(img, (tile_w, th), interpolation=cv2.INTER_AREA)
        m = cv2.resize(masks[i], (tile_w, th), interpolation=cv2.INTER_NEAREST) > 0
        over = img.astype(np.float32)
        over[~m] *= 0.35
        over[m] = 0.7 * over[m] + 0.3 * np.array([60, 200, 60], np.float32)
        tile = over.astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(tile, contours, -1, (0, 255, 255), 1)
        cv2.putText(tile, labels[i], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    if not tiles:
        return
    th = max(t.shape[0] for t in tiles)
    rows = []
    for r in range(0, len(tiles), cols):
        row = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0))) for t in tiles[r:r + cols]]
        row += [np.zeros((th, tile_w, 3), np.uint8)] * (cols - len(row))
        rows.append(np.hstack(row))
    write_image(path, np.vstack(rows))


def mask_report(records: list[dict[str, Any]], masks: Sequence[np.ndarray], cfg: MasksConfig,
                model: dict[str, Any], hull: dict[str, Any]) -> dict[str, Any]:
    """Stage B's report: ``records`` (one per frame) completed in place with the masks'
    foreground fractions and the ``empty`` and ``far_from_neighbours`` flags; ``model``
    describes the ONNX model, ``hull`` the cut to the visual hull."""
    for mask, r in zip(masks, records, strict=True):
        r["foreground_fraction"] = round(float(np.count_nonzero(mask)) / mask.size, 5)
        if not np.any(mask) and "empty" not in r["flags"]:
            r["flags"].append("empty")
    outliers = flag_outliers([r["foreground_fraction"] for r in records], cfg.outlier_ratio)
    for r, o in zip(records, outliers, strict=True):
        if o:
            r["flags"].append("far_from_neighbours")
    flagged = [r["frame"] for r in records if r["flags"] and r["flags"] != ["touches_border"]]
    empty = [r["frame"] for r in records if "empty" in r["flags"]]
    return {
        "backend": cfg.backend, "refine": cfg.refine, **model,
        "prior": cfg.prior if cfg.use_markers else "none",
        "frames_with_map_prior": sum(r["prior"] == "map" for r in records),
        "hull": hull,
        "frames": len(records), "flagged": flagged, "empty": empty,
        "mean_foreground_fraction": float(np.mean([r["foreground_fraction"] for r in records])),
        "per_frame": records,
    }
