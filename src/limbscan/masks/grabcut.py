"""The per-frame segmentation of stage B: the model (or GrabCut with no weights) inside
the marker prior's bounds, the component(s) standing on the base, the base's side
faces added, holes filled (:func:`segment_frame`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from limbscan.config import MasksConfig
from limbscan.masks.onnx import OnnxSegmenter
from limbscan.masks.prior import MarkerPrior
from limbscan.masks.quality import mask_iou

log = logging.getLogger(__name__)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes of a binary (0/255) mask."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 255)
    holes = cv2.bitwise_not(flood)[1:-1, 1:-1]
    return cv2.bitwise_or(mask, holes)


def keep_on_base(mask: np.ndarray, base_mask: np.ndarray | None) -> np.ndarray:
    """Keep the connected components touching the base region (else the largest)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return mask
    keep = np.zeros(n, np.uint8)
    if base_mask is not None:
        keep[labels[base_mask > 0]] = 255
        keep[0] = 0
    if not keep.any():
        keep[int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) + 1] = 255
    return np.asarray(keep[labels])


def _polygon_mask(shape: tuple[int, int], poly: np.ndarray | None) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    if poly is not None and len(poly) >= 3:
        cv2.fillPoly(m, [poly.reshape(-1, 1, 2)], 255)
    return m


def crop_box(shape: tuple[int, int], roi: np.ndarray | None, pad: float = 0.05
             ) -> tuple[int, int, int, int]:
    """Bounding box ``(x0, y0, x1, y1)`` of the ROI, padded and clipped to the image."""
    h, w = shape
    if roi is None or len(roi) < 3:
        return 0, 0, w, h
    x0, y0 = roi.min(axis=0)
    x1, y1 = roi.max(axis=0)
    px, py = pad * (x1 - x0), pad * (y1 - y0)
    bx0, by0 = int(max(0, np.floor(x0 - px))), int(max(0, np.floor(y0 - py)))
    bx1, by1 = int(min(w, np.ceil(x1 + px))), int(min(h, np.ceil(y1 + py)))
    if bx1 - bx0 < 16 or by1 - by0 < 16:
        return 0, 0, w, h
    return bx0, by0, bx1, by1


def sweep(mask: np.ndarray, prior: MarkerPrior, dz_mm: float,
          shift: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The mask swept along the base normal by ``dz_mm`` (negative: down), taking its pixels
    as points of the marker plane, in a crop whose top-left corner is at ``shift``."""
    h0 = prior.plane_homography(0.0)
    if h0 is None or dz_mm == 0 or not np.any(mask):
        return mask
    S = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]], [0.0, 0.0, 1.0]])
    S_inv = np.linalg.inv(S)
    to_plane = np.linalg.inv(h0) @ S

    def moved(z: float) -> np.ndarray:
        hz = prior.plane_homography(z)
        assert hz is not None
        return np.asarray(S_inv @ hz @ to_plane)

    ys, xs = np.nonzero(mask)
    probe = np.array([[xs.min(), ys.min()], [xs.max(), ys.min()], [xs.max(), ys.max()],
                      [xs.min(), ys.max()]], np.float64).reshape(-1, 1, 2)
    shift_px = cv2.perspectiveTransform(probe, moved(dz_mm)) - probe
    steps = int(np.clip(np.ceil(np.abs(shift_px).max() / 1.5), 1, 64))
    out = mask.copy()
    h, w = mask.shape
    for k in range(1, steps + 1):
        out = cv2.bitwise_or(out, cv2.warpPerspective(mask, moved(dz_mm * k / steps), (w, h),
                                                      flags=cv2.INTER_NEAREST))
    return out


def drop_floating(mask: np.ndarray, prior: MarkerPrior, shift: tuple[int, int],
                  ground_mm: float, min_gap: int) -> np.ndarray:
    """Remove what does not stand on the base: the object rests on the base, so below any
    of its pixels (toward the vertical vanishing point) lies more object or the base. A
    lower edge of the mask with at least ``min_gap`` px of background below it whose ray
    meets the ground (``ground_mm`` under the marker plane) outside the prism's foot, or
    not at all, is a background object seen beside or behind the limb: the run of mask
    pixels above that edge is removed."""
    if prior.plane is None or prior.foot_radius <= 0 or not np.any(mask):
        return mask
    K, centre, basis = prior.plane
    h, w = mask.shape
    edge = (mask > 0) & (cv2.erode(mask, np.ones((3, 3), np.uint8)) == 0)
    ys, xs = np.nonzero(edge)
    px = np.column_stack([xs + shift[0], ys + shift[1]]).astype(np.float64)
    vp = K @ -basis[:, 2]  # vanishing point of the downward vertical
    if abs(vp[2]) > 1e-9 * np.linalg.norm(vp):
        d = (vp[:2] / vp[2] - px) * np.sign(vp[2])
    else:
        d = np.tile(vp[:2], (len(px), 1))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    # The gap is looked for in the mask grown by 2 px, so that the outline of a side of
    # the limb (which runs along the vertical) is no lower edge.
    grown = cv2.dilate(mask, np.ones((5, 5), np.uint8))
    t = np.arange(4, min_gap + 4, dtype=np.float64)
    below = px[:, None, :] + t[None, :, None] * d[:, None, :] - np.asarray(shift, np.float64)
    bx, by = np.round(below[..., 0]).astype(int), np.round(below[..., 1]).astype(int)
    inside = (bx >= 0) & (bx < w) & (by >= 0) & (by < h)
    hit = np.zeros(bx.shape, bool)
    hit[inside] = grown[by[inside], bx[inside]] > 0
    gap = ~np.any(hit, axis=1)
    if not np.any(gap):
        return mask
    # The rays of the edge pixels with a gap below: where do they meet the ground?
    rays = np.linalg.solve(K, np.column_stack([px[gap], np.ones(int(gap.sum()))]).T).T
    up = basis[:, 2]
    ground = centre - ground_mm * up
    denom = rays @ up
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground @ up) / denom
    P = rays * s[:, None]
    r = np.linalg.norm((P - ground) @ basis[:, :2], axis=1)
    far = ~np.isfinite(s) | (s <= 0) | ~np.isfinite(r) | (r > prior.foot_radius)
    if not np.any(far):
        return mask
    idx = np.flatnonzero(gap)[far]
    length = int(np.hypot(h, w))
    t_up = np.arange(0, length, dtype=np.float64)
    col = px[idx][:, None, :] - t_up[None, :, None] * d[idx][:, None, :] - np.asarray(
        shift, np.float64)
    cx, cy = np.round(col[..., 0]).astype(int), np.round(col[..., 1]).astype(int)
    ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    on = np.zeros(cx.shape, bool)
    on[ok] = mask[cy[ok], cx[ok]] > 0
    run = np.cumprod(on, axis=1).astype(bool)
    out = mask.copy()
    out[cy[run], cx[run]] = 0
    log.debug("floating: %d edge pixels, %d px removed", len(idx),
              int(np.count_nonzero(mask)) - int(np.count_nonzero(out)))
    return out


def _sweep_reach(prior: MarkerPrior, depth_mm: float, shift: tuple[int, int],
                 shape: tuple[int, int]) -> int:
    """The farthest (px, rounded up, plus a margin) that sweeping by +-``depth_mm`` moves
    a point of a crop of ``shape`` at ``shift``: a part of a mask is swept within its box
    grown by this much, which gives the same pixels as sweeping the whole crop."""
    h, w = shape
    h0 = prior.plane_homography(0.0)
    if h0 is None:
        return max(h, w)
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    pts = (np.column_stack([gx.ravel(), gy.ravel()]) + np.asarray(shift, np.float64)).reshape(-1, 1, 2)
    reach = 0.0
    for z in (depth_mm, -depth_mm):
        hz = prior.plane_homography(z)
        if hz is None:
            return max(h, w)
        moved = cv2.perspectiveTransform(pts, hz @ np.linalg.inv(h0))
        reach = max(reach, float(np.abs(moved - pts).max()))
    return int(np.ceil(reach)) + 3


def add_base_sides(image: np.ndarray, mask: np.ndarray, prior: MarkerPrior, depth_mm: float,
                   shift: tuple[int, int], paper: np.ndarray | None,
                   min_contrast: float = 12.0) -> np.ndarray:
    """Add the base's side faces under the mask's outline, ``depth_mm`` deep.

    Each connected part of the band that sweeping the mask down adds is taken when

    * the strip of the mask just above it is the base's white top (its median grey at
      least 0.8 of the paper's, the bright grey of the marker outline ``paper``): where
      the mask already holds the side faces, that strip is the dark side face and the
      band is ground;
    * and the band does not look like what lies beyond it, one more band down (median
      colours at least ``min_contrast`` apart in CIELAB; not tested where nothing lies
      beyond, or less than a quarter of the band's area, out of the crop): for a base
      with no side faces seen (a sheet on the floor) the band is floor, as is what lies
      beyond."""
    swept = sweep(mask, prior, -depth_mm, shift)
    band = (swept > 0) & (mask == 0)
    if np.count_nonzero(band) < 16:
        return mask
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB).astype(np.float32) if image.ndim == 3 else \
        gray[..., None].astype(np.float32)
    if paper is not None and np.any(paper):
        level = float(np.percentile(gray[paper > 0], 75))
    else:
        level = float(np.percentile(gray[mask > 0], 75))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(band.astype(np.uint8), connectivity=8)
    out = mask.copy()
    h, w = mask.shape
    reach = _sweep_reach(prior, depth_mm, shift, (h, w))
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < 8:
            continue
        x, y, bw, bh = stats[k, :4]
        bx0, by0 = max(0, x - reach), max(0, y - reach)
        bx1, by1 = min(w, x + bw + reach), min(h, y + bh + reach)
        box = (slice(by0, by1), slice(bx0, bx1))
        sel = comp[box] == k
        sel_u8 = sel.astype(np.uint8) * 255
        local = (shift[0] + bx0, shift[1] + by0)
        above = (sweep(sel_u8, prior, depth_mm, local) > 0) & (mask[box] > 0)
        beyond = (sweep(sel_u8, prior, -depth_mm, local) > 0) & (swept[box] == 0)
        if not np.any(above):
            continue
        med = float(np.median(gray[box][above]))
        if np.count_nonzero(beyond) >= max(8, 0.25 * np.count_nonzero(sel)):
            contrast = float(np.linalg.norm(np.median(lab[box][sel], axis=0)
                                            - np.median(lab[box][beyond], axis=0)))
        else:  # the band runs out of the crop: nothing (or too little) to compare it with
            contrast = float("inf")
        log.debug("base side part %d: %d px, strip above %.0f (paper %.0f), contrast %.1f", k,
                  np.count_nonzero(sel), med, level, contrast)
        if med >= 0.8 * level and contrast >= min_contrast:
            out[box][sel] = 255
    return out


@dataclass
class FrameMask:
    mask: np.ndarray
    markers: int
    flags: list[str]


def grabcut_mask(image: np.ndarray, init: np.ndarray, size: int, iterations: int) -> np.ndarray:
    """GrabCut on ``image`` with an initial GC_* label map, at most ``size`` px on the long side;
    returns a 0/255 mask at the image's size."""
    h, w = image.shape[:2]
    s = min(1.0, size / max(h, w))
    if s < 1.0:
        sw, sh = max(8, round(w * s)), max(8, round(h * s))
        small = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
        lab = cv2.resize(init, (sw, sh), interpolation=cv2.INTER_NEAREST)
    else:
        small, lab = image, init.copy()
    if not np.any((lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)) or \
            not np.any((lab == cv2.GC_BGD) | (lab == cv2.GC_PR_BGD)):
        fg = (lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)
        out = np.where(fg, 255, 0).astype(np.uint8)
    else:
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(0)  # GrabCut's k-means start draws from OpenCV's RNG: same input, same mask
        cv2.grabCut(small, lab, (0, 0, 0, 0), bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
        out = np.where((lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD), 255, 0).astype(np.uint8)
    if s < 1.0:
        up = cv2.resize(out.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        out = np.where(up >= 127.5, 255, 0).astype(np.uint8)
    return out


def _model_mask(crop: np.ndarray, model: OnnxSegmenter, threshold: float, roi: np.ndarray,
                base: np.ndarray | None, seed: np.ndarray | None) -> np.ndarray:
    """Model mask of a crop: a first pass over the whole crop, then a second pass on the
    box around the object found (more model pixels on the object's outline)."""
    ch, cw = crop.shape[:2]
    m: np.ndarray = np.where(model.probability(crop) >= threshold, 255, 0).astype(np.uint8)
    m = cv2.bitwise_and(m, roi)
    m = keep_on_base(m, seed)
    if base is not None:
        m = cv2.bitwise_or(m, base)
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return m
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    px, py = 0.08 * (x1 - x0) + 4, 0.08 * (y1 - y0) + 4
    bx0, by0 = int(max(0, x0 - px)), int(max(0, y0 - py))
    bx1, by1 = int(min(cw, x1 + px)), int(min(ch, y1 + py))
    if (bx1 - bx0) * (by1 - by0) > 0.7 * cw * ch:
        return m
    sub = np.where(model.probability(crop[by0:by1, bx0:bx1]) >= threshold, 255, 0).astype(np.uint8)
    out: np.ndarray = np.zeros_like(m)
    out[by0:by1, bx0:bx1] = sub
    out = cv2.bitwise_and(out, roi)
    out = keep_on_base(out, seed)
    if base is not None:
        out = cv2.bitwise_or(out, base)
    # A tight crop can change what the model finds salient (e.g. it drops the base when
    # the base fills the crop): keep the second pass only when it agrees with the first.
    return out if mask_iou(out, m) >= 0.9 else m


def segment_frame(image: np.ndarray, cfg: MasksConfig, prior: MarkerPrior | None,
                  model: OnnxSegmenter | None) -> FrameMask:
    """Mask (0/255, image size) of the limb and its marker base in one BGR frame."""
    h, w = image.shape[:2]
    flags: list[str] = []
    if prior is None:
        flags.append("no_markers")
    roi = prior.roi if prior is not None else None
    base = prior.base if prior is not None else None
    x0, y0, x1, y1 = crop_box((h, w), roi)
    crop = image[y0:y1, x0:x1]
    ch, cw = crop.shape[:2]
    shift = np.array([x0, y0], np.int32)
    roi_c: np.ndarray
    # a plane and ring fitted to a few markers seen from low down can be far off: the
    # tighter bounds and the floating-part test need markers around the base
    sure = prior is not None and prior.n_markers >= cfg.min_markers_for_bounds
    if prior is not None and prior.bounds and sure:
        roi_c = np.zeros((ch, cw), np.uint8)
        for poly in prior.bounds:
            roi_c = cv2.bitwise_or(roi_c, _polygon_mask((ch, cw), poly - shift))
    elif roi is not None:
        roi_c = _polygon_mask((ch, cw), roi - shift)
    else:
        roi_c = np.full((ch, cw), 255, np.uint8)
    base_c = _polygon_mask((ch, cw), base - shift) if base is not None else None
    quads_c = np.zeros((ch, cw), np.uint8)
    if prior is not None:
        for q in prior.quads:
            cv2.fillConvexPoly(quads_c, (q - shift).reshape(-1, 1, 2), 255)
    seed_c = None
    if base_c is not None:
        k = max(3, int(0.03 * float(np.hypot(ch, cw))) | 1)
        seed_c = cv2.dilate(base_c, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        if prior is not None and prior.column is not None:
            seed_c = cv2.bitwise_or(seed_c, _polygon_mask((ch, cw), prior.column - shift))
    if cfg.backend == "onnx":
        if model is None:
            raise ValueError("the onnx backend needs a model")
        m = _model_mask(crop, model, cfg.threshold, roi_c, base_c, seed_c)
        if cfg.refine == "grabcut":
            # The model keeps the limb's outline; GrabCut, seeded with the model's mask and
            # the marker outline as object, may only add to it (the parts of the base that a
            # salient-object model leaves out when the base fills the view).
            init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
            init[roi_c > 0] = cv2.GC_PR_BGD
            init[m > 0] = cv2.GC_PR_FGD
            k = max(3, int(0.02 * float(np.hypot(ch, cw))) | 1)
            init[cv2.erode(m, np.ones((k, k), np.uint8)) > 0] = cv2.GC_FGD
            init[quads_c > 0] = cv2.GC_FGD
            extra = grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)
            extra = keep_on_base(cv2.bitwise_and(extra, roi_c), seed_c)
            m = cv2.bitwise_or(m, extra)
    else:
        init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
        if roi is None:
            mx, my = cw // 5, ch // 5
            init[my:ch - my, mx:cw - mx] = cv2.GC_PR_BGD
            init[ch // 3:2 * ch // 3, cw // 3:2 * cw // 3] = cv2.GC_PR_FGD
        else:
            init[roi_c > 0] = cv2.GC_PR_BGD
            if base_c is not None:
                init[base_c > 0] = cv2.GC_PR_FGD
            if prior is not None and prior.column is not None:
                # The markers surround the object: the column over their centre is on it.
                init[_polygon_mask((ch, cw), prior.column - shift) > 0] = cv2.GC_FGD
            init[quads_c > 0] = cv2.GC_FGD
        m = grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)
        m = cv2.bitwise_and(m, roi_c)
    m = keep_on_base(m, seed_c)
    if prior is not None and cfg.drop_floating and sure:
        gap = max(4, int(0.03 * float(np.hypot(ch, cw))))
        kept = keep_on_base(drop_floating(m, prior, (x0, y0), cfg.base_thickness_mm, gap), seed_c)
        dropped = (m > 0) & (kept == 0)
        if np.count_nonzero(dropped) > 0.001 * ch * cw:
            # What was dropped is a background object: with its colours as background,
            # GrabCut may remove the rest of it (e.g. where it shows above the limb's top).
            init = np.full((ch, cw), cv2.GC_BGD, np.uint8)
            init[kept > 0] = cv2.GC_PR_FGD
            if base_c is not None:
                init[base_c > 0] = cv2.GC_FGD
            if prior is not None and prior.column is not None:
                init[(_polygon_mask((ch, cw), prior.column - shift) > 0) & (kept > 0)] = \
                    cv2.GC_FGD
            cut = keep_on_base(cv2.bitwise_and(
                kept, grabcut_mask(crop, init, cfg.grabcut_size, cfg.grabcut_iterations)), seed_c)
            # A cut that takes a large part of the object is taking the limb: refused.
            log.debug("cut after dropping %d px: %d of %d px removed", np.count_nonzero(dropped),
                      np.count_nonzero(kept) - np.count_nonzero(cut), np.count_nonzero(kept))
            if np.count_nonzero(kept) - np.count_nonzero(cut) <= 0.25 * np.count_nonzero(kept):
                kept = cut
        m = kept
    if base_c is not None:
        m = cv2.bitwise_or(m, base_c)
    if prior is not None and cfg.base_thickness_mm > 0:
        paper = cv2.bitwise_and(base_c, cv2.bitwise_not(quads_c)) if base_c is not None else None
        m = add_base_sides(crop, m, prior, cfg.base_thickness_mm, (x0, y0), paper)
    m = fill_holes(m)
    full = np.zeros((h, w), np.uint8)
    full[y0:y1, x0:x1] = m
    if not np.any(full):
        flags.append("empty")
    else:
        edge = np.concatenate([full[0], full[-1], full[:, 0], full[:, -1]])
        if np.any(edge):
            flags.append("touches_border")
    return FrameMask(full, prior.n_markers if prior is not None else 0, flags)
