"""Depth maps from rectified stereo pairs: OpenCV semi-global matching + NCC sub-pixel refinement.

Each depth map lives in the *rectified* reference camera (the reference camera
rotated by the rectifying rotation, with the rectified intrinsics), so no
re-sampling of depths is needed: the fusion treats it as one more pinhole camera.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from limbscan.dense.views import F32, FloatArray, View, project

log = logging.getLogger(__name__)


@dataclass
class DepthMap:
    """A depth map (mm along the optical axis; 0 = no depth) of a pinhole camera."""

    name: str
    depth: NDArray[np.float32]
    K: FloatArray
    R: FloatArray
    t: FloatArray
    image: NDArray[np.uint8] | None = None
    """The rectified reference image (grey), for colours and previews."""
    support: NDArray[np.uint8] | None = None
    """Per pixel, how many neighbouring depth maps confirm the depth (after filtering)."""
    cos: NDArray[np.float32] | None = None
    """Per pixel, |cos| of the angle between the viewing ray and the surface normal
    (estimated from the depth map); the fusion weighs each depth by it."""
    source: str = ""
    """Name of the stereo partner the depths were matched against."""

    @property
    def size(self) -> tuple[int, int]:
        return int(self.depth.shape[1]), int(self.depth.shape[0])

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.asarray(self.depth > 0)

    @property
    def center(self) -> FloatArray:
        return -self.R.T @ self.t

    def points(self, min_support: int = 0) -> tuple[F32, NDArray[np.intp]]:
        """World points of the valid pixels (3 x N float32) and their flat pixel indices."""
        sel = self.valid
        if min_support > 0 and self.support is not None:
            sel = sel & (self.support >= min_support)
        idx = np.flatnonzero(sel)
        w = self.depth.shape[1]
        v, u = np.divmod(idx, w)
        z = self.depth.reshape(-1)[idx].astype(np.float32)
        Kinv = np.linalg.inv(self.K)
        pix = np.stack([u, v, np.ones_like(u)]).astype(np.float32)
        cam = (Kinv.astype(np.float32) @ pix) * z[None, :]
        world = self.R.T.astype(np.float32) @ (cam - self.t.astype(np.float32)[:, None])
        return world, idx

    def project(self, pts: F32) -> tuple[F32, F32, F32]:
        """``u, v, z`` of world points given as 3 x N float32."""
        return project(self.K, self.R, self.t, pts)


@dataclass(frozen=True)
class StereoParams:
    """Semi-global matching settings (sizes in pixels of the depth-map images)."""

    block_size: int = 5
    uniqueness: int = 5
    speckle_window: int = 60
    speckle_range: int = 2
    mask_erode_px: int = 2
    """The object mask is eroded by this many pixels: block matching pulls the background's
    texture into depths on the limb's outline."""
    ncc_refine: bool = True
    ncc_window: int = 7
    ncc_steps: tuple[float, ...] = (1.0, 0.5, 0.25)
    """Offsets (px) of the successive NCC parabola fits of :func:`refine_ncc`."""
    min_ncc: float = 0.5
    """Depths whose windowed NCC between the rectified images is lower are dropped."""
    disparity_margin: int = 8
    edge_px: int = 3
    """Depths within this many pixels of a depth jump (e.g. limb over base) are dropped:
    block matching smears the nearer surface across the jump ("foreground fattening")."""
    jump_mm: float = 8.0
    edge_far_px: int = 2
    """Depths within this many pixels of a nearer surface (the far side of a depth jump)
    are dropped too: a point on the near surface's rim projects onto them by rounding
    and would read free space through the limb."""
    normal_px: int = 2
    """Half-width (px) of the central differences that estimate the depth map's normals."""
    frame_margin_px: int = 16
    """The rectified images frame the reference mask's bounding box with this margin."""
    max_frame_scale: float = 1.5
    """...and are at most this many times the original width and height."""


def _sgbm(params: StereoParams, min_disp: int, num_disp: int) -> cv2.StereoSGBM:
    bs = params.block_size
    return cv2.StereoSGBM.create(
        minDisparity=min_disp, numDisparities=num_disp, blockSize=bs,
        P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=1, preFilterCap=63,
        uniquenessRatio=params.uniqueness, speckleWindowSize=params.speckle_window,
        speckleRange=params.speckle_range, mode=cv2.StereoSGBM_MODE_SGBM_3WAY)


def _box_mean(img: NDArray[np.float32], win: int) -> NDArray[np.float32]:
    out = np.asarray(cv2.blur(img, (win, win), borderType=cv2.BORDER_REFLECT), dtype=np.float32)
    return out


def refine_ncc(left: NDArray[np.float32], right: NDArray[np.float32], disp: NDArray[np.float32],
               valid: NDArray[np.bool_], win: int, min_ncc: float = 0.5,
               steps: tuple[float, ...] = (1.0, 0.5, 0.25)) -> NDArray[np.float32]:
    """Sub-pixel disparity refinement: parabolas through windowed NCC, one per step.

    Each step warps the right image by the current disparity map (plus -s, 0, +s) with
    ``cv2.remap``, fits a parabola through each pixel's windowed NCC (box filters, so
    the step is vectorised) and moves the pixel to its vertex, by at most s. The windows
    see the current map, not one disparity, so later steps recover the curvature that
    the matcher's smoothness flattened: with one 1 px step (before) a dome kept half its
    missing height at the apex (``tests/test_dense.py``). On the ``tt-conical`` ci
    frames with true poses the dense points on the distal dome went from 0.29 to 0.17 mm
    inside (median), the flanks from 0.05 to 0.01 mm outside; the per-pixel scatter grows
    (the fusion averages it). Pixels whose NCC at the matcher's disparity is under
    ``min_ncc`` are dropped.
    """
    h, w = left.shape
    xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w))
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).copy()
    d = np.where(valid, disp, 0.0).astype(np.float32)
    mu_l = _box_mean(left, win)
    var_l = _box_mean(left * left, win) - mu_l * mu_l
    first: NDArray[np.float32] | None = None
    for step in steps:
        scores = []
        for off in (-step, 0.0, step):
            mx = (xs - d - off).astype(np.float32)
            warped = np.asarray(cv2.remap(right, mx, ys, cv2.INTER_CUBIC,
                                          borderMode=cv2.BORDER_REFLECT), dtype=np.float32)
            mu_r = _box_mean(warped, win)
            var_r = _box_mean(warped * warped, win) - mu_r * mu_r
            cov = _box_mean(left * warped, win) - mu_l * mu_r
            scores.append(cov / np.sqrt(np.maximum(var_l * var_r, 1e-6)))
        s_m, s_0, s_p = scores
        if first is None:
            first = s_0
        denom = s_m - 2.0 * s_0 + s_p
        ok = valid & (denom < -1e-6)
        delta = np.zeros_like(d)
        np.divide(0.5 * (s_m - s_p), denom, out=delta, where=ok)
        d = np.where(ok, d + step * np.clip(delta, -1.0, 1.0), d).astype(np.float32)
    if first is not None:  # weak correlation: drop the pixel
        d[valid & (first < min_ncc)] = 0.0
    d[~valid] = 0.0
    return d


def drop_depth_edges(depth: NDArray[np.float32], radius: int, jump_mm: float) -> None:
    """Zero (in place) near-side depths within ``radius`` pixels of a farther surface.

    Only the near side is dropped: the smeared pixels carry the near depth, while the
    far side (e.g. the base beside the limb) stays to carve the free space above it.
    """
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    valid = depth > 0
    hi = cv2.dilate(depth, k)
    jump = valid & ((hi - depth) > jump_mm)
    depth[jump] = 0.0


def drop_far_edges(depth: NDArray[np.float32], radius: int, jump_mm: float) -> None:
    """Zero (in place) far-side depths within ``radius`` pixels of a nearer surface."""
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    valid = depth > 0
    near = np.where(valid, depth, np.float32(np.inf)).astype(np.float32)
    lo = cv2.erode(near, k)
    depth[valid & ((depth - lo) > jump_mm)] = 0.0


def ray_normal_cos(depth: NDArray[np.float32], K: FloatArray, half: int) -> NDArray[np.float32]:
    """|cos| of the angle between each pixel's ray and the depth map's surface normal.

    Normals are the cross product of central differences of the back-projected points
    over ``half`` pixels; 0 where a difference reaches an invalid pixel.
    """
    h, w = depth.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    u = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    X = depth * u[None, :]
    Y = depth * v[:, None]
    P = np.stack([X, Y, depth], axis=-1)
    valid = depth > 0
    k = half
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, k:-k] = P[:, 2 * k:] - P[:, : -2 * k]
    dv[k:-k] = P[2 * k:] - P[: -2 * k]
    ok = np.zeros_like(valid)
    ok[k:-k, k:-k] = (valid[k:-k, 2 * k:] & valid[k:-k, : -2 * k] & valid[2 * k:, k:-k]
                      & valid[: -2 * k, k:-k] & valid[k:-k, k:-k])
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    rn = np.linalg.norm(P, axis=-1)
    dot = np.abs(np.einsum("ijk,ijk->ij", n, P))
    cos = np.zeros(depth.shape, np.float32)
    good = ok & (nn > 0) & (rn > 0)
    cos[good] = (dot[good] / (nn[good] * rn[good])).astype(np.float32)
    return cos


def _mask_corners(mask: NDArray[np.bool_]) -> NDArray[np.float64] | None:
    """The four corners (2 x 4, px) of the mask's bounding box; None for an empty mask."""
    ys, xs = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    if not len(ys):
        return None
    x0, x1, y0, y1 = float(xs[0]) - 0.5, float(xs[-1]) + 0.5, float(ys[0]) - 0.5, float(ys[-1]) + 0.5
    return np.array([[x0, x1, x1, x0], [y0, y0, y1, y1]])


def _rectified_box(view: View, R_rect: FloatArray, P: FloatArray, roi: FloatArray | None
                   ) -> NDArray[np.float64] | None:
    """Bounding box (x0, y0, x1, y1) of ``view``'s mask in its rectified image (P's pixels),
    cut to the projection of the ``roi`` points (3 x N world) when given; None for an
    empty mask or one that reaches behind the rectified camera."""
    corners = _mask_corners(view.mask)
    if corners is None:
        return None
    H = P[:3, :3] @ R_rect @ np.linalg.inv(view.K)
    q = H @ np.vstack([corners, np.ones(4)])
    if (q[2] <= 1e-9).any():
        return None
    x, y = q[0] / q[2], q[1] / q[2]
    box = np.array([x.min(), y.min(), x.max(), y.max()])
    if roi is not None:
        c = P[:3, :3] @ R_rect @ (view.R @ roi + view.t.reshape(3, 1))
        if (c[2] > 1e-9).all():
            u, v = c[0] / c[2], c[1] / c[2]
            cut = np.array([max(box[0], u.min()), max(box[1], v.min()),
                            min(box[2], u.max()), min(box[3], v.max())])
            if cut[2] > cut[0] and cut[3] > cut[1]:
                box = cut
    return box


def rectified_frame(ref: View, src: View, R1: FloatArray, R2: FloatArray, P1: FloatArray,
                    P2: FloatArray, pad_px: tuple[int, int, int], max_scale: float,
                    roi: FloatArray | None = None) -> tuple[FloatArray, tuple[int, int]] | None:
    """Rectified intrinsics of the reference view and the image size that frame its
    object mask (``cv2.stereoRectify`` keeps the original size and principal point: at
    wide angles its rotation pushed half the limb out of the image).

    ``pad_px`` is the margin (left, right, top/bottom) around the mask's box (cut to the
    ``roi`` points' projection when given); the rows also cover the source mask's. The
    size is at most ``max_scale`` times the original. None when the masks do not map into
    the rectified images."""
    box1 = _rectified_box(ref, R1, P1, roi)
    box2 = _rectified_box(src, R2, P2, roi)
    if box1 is None or box2 is None:
        return None
    w0, h0 = ref.size
    left, right, rows = pad_px
    x0 = float(np.floor(box1[0] - left))
    y0 = float(np.floor(min(box1[1], box2[1]) - rows))
    width = min(int(np.ceil(box1[2] + right - x0)), int(max_scale * w0))
    height = min(int(np.ceil(max(box1[3], box2[3]) + rows - y0)), int(max_scale * h0))
    if width < 16 or height < 16:
        return None
    K1 = np.array(P1[:3, :3], dtype=np.float64)
    K1[0, 2] -= x0
    K1[1, 2] -= y0
    return K1, (width, height)


def compute_depth(ref: View, src: View, depth_range: tuple[float, float],
                  params: StereoParams | None = None, roi: FloatArray | None = None
                  ) -> DepthMap | None:
    """Depth map of ``ref`` from the pair (ref, src), in ref's rectified camera.

    ``depth_range`` is the object's (min, max) depth in the reference camera (mm),
    which bounds the disparity search. The rectified images frame the reference
    view's mask (within the projection of the ``roi`` points, 3 x N world, when given;
    e.g. the corners of the limb's box), and the source image is shifted so the search is centred on zero
    disparity (a short search, no lost border). Returns ``None`` when the pair does not
    rectify horizontally.
    """
    params = params or StereoParams()
    size = ref.size
    R_rel = src.R @ ref.R.T
    t_rel = src.t - R_rel @ ref.t
    rect = cv2.stereoRectify(ref.K, np.zeros(5), src.K, np.zeros(5), size, R_rel,
                             t_rel.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    R1, R2, P1, P2 = (np.asarray(m, dtype=np.float64) for m in rect[:4])
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        log.debug("pair %s/%s rectifies vertically, skipped", ref.name, src.name)
        return None
    fb = -float(P2[0, 3])  # disparity = fb / Z + (cx1 - cx2)
    zmin, zmax = depth_range
    # Depth in the rectified camera differs slightly from the original one; pad the range.
    d_a, d_b = fb / (zmax * 1.05), fb / (zmin * 0.95)
    lo, hi = min(d_a, d_b), max(d_a, d_b)
    shift = float(np.round(0.5 * (lo + hi)))  # cx2 = cx1 + shift: disparities around 0
    min_disp = int(np.floor(lo - shift)) - params.disparity_margin
    num_disp = int(np.ceil((hi - shift - min_disp + params.disparity_margin) / 16.0)) * 16
    # Semi-global matching leaves max_disp columns on the left and -min_disp on the right
    # without a disparity: the frame's margins hold them.
    m = params.frame_margin_px
    pads = (m + max(min_disp + num_disp, 0), m + max(-min_disp, 0), m)
    frame = rectified_frame(ref, src, R1, R2, P1, P2, pads, params.max_frame_scale, roi)
    if frame is None:
        return None
    K1, rsize = frame
    K2 = K1.copy()
    K2[0, 2] += shift
    m1x, m1y = cv2.initUndistortRectifyMap(ref.K, np.zeros(5), R1, K1, rsize, cv2.CV_32FC1)
    m2x, m2y = cv2.initUndistortRectifyMap(src.K, np.zeros(5), R2, K2, rsize, cv2.CV_32FC1)
    left = np.asarray(cv2.remap(ref.grey(), m1x, m1y, cv2.INTER_LINEAR), dtype=np.uint8)
    right = np.asarray(cv2.remap(src.grey(), m2x, m2y, cv2.INTER_LINEAR), dtype=np.uint8)
    mask = cv2.remap(ref.mask.astype(np.uint8), m1x, m1y, cv2.INTER_NEAREST) > 0
    if params.mask_erode_px > 0:
        k = 2 * params.mask_erode_px + 1
        mask = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    raw = _sgbm(params, min_disp, num_disp).compute(left, right).astype(np.float32) / 16.0
    valid = mask & (raw >= min_disp)
    if params.ncc_refine:
        disp = refine_ncc(left.astype(np.float32), right.astype(np.float32), raw, valid,
                          params.ncc_window, params.min_ncc, params.ncc_steps)
    else:
        disp = np.where(valid, raw, 0.0).astype(np.float32)
    valid = valid & (disp != 0)
    depth = np.zeros(disp.shape, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth[valid] = (fb / (disp[valid] + np.float32(shift))).astype(np.float32)
    depth[(depth < zmin * 0.9) | (depth > zmax * 1.1)] = 0.0
    if params.edge_px > 0 or params.edge_far_px > 0:
        src_depth = depth.copy()
        if params.edge_px > 0:
            drop_depth_edges(depth, params.edge_px, params.jump_mm)
        if params.edge_far_px > 0:
            far = src_depth.copy()
            drop_far_edges(far, params.edge_far_px, params.jump_mm)
            depth[far == 0] = 0.0
    R_r = R1 @ ref.R
    t_r = R1 @ ref.t
    cos = ray_normal_cos(depth, K1, params.normal_px)
    return DepthMap(ref.name, depth, K1, R_r, t_r, left, cos=cos, source=src.name)
