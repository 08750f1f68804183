"""Camera imperfections applied to rendered frames: lens distortion, motion blur,
exposure variation and sensor noise. Each is switchable and driven by a seeded RNG.

Frames stay in linear light (float) through distortion and motion blur, as in a camera,
and are encoded with the sRGB tone curve by :func:`apply_exposure_and_noise`."""

from __future__ import annotations

import math

import cv2
import numpy as np

from limbscan import srgb
from limbscan.inputs import CameraIntrinsics


def motion_blur_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    """A normalised linear-motion kernel (an antialiased line of ``length_px``)."""
    ss = 8
    size = math.ceil(length_px) | 1
    size = max(size + 2, 3)
    big = np.zeros((size * ss, size * ss), np.float32)
    c = (size * ss - 1) / 2.0
    dx, dy = math.cos(angle_rad) * length_px * ss / 2, math.sin(angle_rad) * length_px * ss / 2
    shift = 4
    p0 = (round((c - dx) * 16), round((c - dy) * 16))
    p1 = (round((c + dx) * 16), round((c + dy) * 16))
    cv2.line(big, p0, p1, 1.0, ss, cv2.LINE_AA, shift)
    k = cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
    s = float(k.sum())
    return k / s if s > 0 else k


def apply_motion_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    k = motion_blur_kernel(length_px, angle_rad)
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REFLECT)


def apply_lens_blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """A Gaussian lens blur (defocus) of the linear-light image."""
    return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def apply_shading(img: np.ndarray, depth: float, rng: np.random.Generator) -> np.ndarray:
    """Uneven light on the linear-light image: it falls off smoothly by up to ``depth``
    along a random direction across the frame (a window on one side, a lamp's fall-off)."""
    h, w = img.shape[:2]
    a = rng.uniform(0.0, 2.0 * np.pi)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    u = ((x - w / 2) * np.cos(a) + (y - h / 2) * np.sin(a)) / (0.5 * np.hypot(w, h))  # -1..1
    gain = 1.0 - depth * 0.5 * (1.0 + np.sin(0.5 * np.pi * np.clip(u, -1.0, 1.0)))
    return img * gain.astype(np.float32)[..., None]


def apply_sharpening(img: np.ndarray, amount: float, radius_px: float = 1.5) -> np.ndarray:
    """An unsharp mask on the encoded uint8 image, as a phone's processing sharpens (halos
    on both sides of every edge)."""
    f = img.astype(np.float32)
    f += amount * (f - cv2.GaussianBlur(f, (0, 0), radius_px))
    return np.clip(np.rint(f), 0, 255).astype(np.uint8)


def apply_exposure_and_noise(img: np.ndarray, gain: float, rng: np.random.Generator | None,
                             read_sigma: float, shot_scale: float) -> np.ndarray:
    """Scale the linear-light image ``img`` (float, [0, 1]) by ``gain``, encode it with the
    sRGB tone curve, and add Gaussian read and shot noise (in 8-bit units); returns
    uint8."""
    f = srgb.to_srgb(np.asarray(img, np.float32) * np.float32(gain))
    if rng is not None and (read_sigma > 0 or shot_scale > 0):
        sigma = np.sqrt(np.float32(read_sigma**2) + np.float32(shot_scale) * f)
        f += sigma * rng.standard_normal(img.shape, dtype=np.float32)
    np.rint(f, out=f)
    np.clip(f, 0, 255, out=f)
    return f.astype(np.uint8)


class DistortionMap:
    """Maps a pinhole render on a larger canvas onto the distorted image of ``camera``."""

    def __init__(self, camera: CameraIntrinsics, margin_px: int = 4) -> None:
        w, h = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        xn = cv2.undistortPoints(pts, camera.K, camera.dist, None, None, None, crit).reshape(-1, 2)
        # check: distorting the result again must give back the pixel grid
        back, _ = cv2.projectPoints(np.column_stack([xn, np.ones(len(xn))]), np.zeros(3), np.zeros(3),
                                    camera.K, camera.dist)
        err = float(np.abs(back.reshape(-1, 2) - pts.reshape(-1, 2)).max())
        if err > 1e-3:
            raise ValueError(f"distortion ({camera.k1}, {camera.k2}) cannot be inverted over the "
                             f"image (error {err:.3g} px); use smaller coefficients")
        u = camera.fx * xn[:, 0]
        v = camera.fy * xn[:, 1]
        u0, v0 = float(u.min()) - margin_px, float(v.min()) - margin_px
        self.canvas_width = math.ceil(float(u.max()) - u0 + margin_px)
        self.canvas_height = math.ceil(float(v.max()) - v0 + margin_px)
        self.canvas_K = np.array([[camera.fx, 0.0, -u0], [0.0, camera.fy, -v0], [0.0, 0.0, 1.0]])
        self.map_x = (u - u0).reshape(h, w).astype(np.float32)
        self.map_y = (v - v0).reshape(h, w).astype(np.float32)

    def apply(self, canvas: np.ndarray, nearest: bool = False) -> np.ndarray:
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(canvas, self.map_x, self.map_y, interp, borderMode=cv2.BORDER_REPLICATE)
