"""A small analytic test scene for the dense backend: a textured half-ellipsoid dome standing on
the plane z = 0 (like a limb on its base), seen from rings of cameras.

Rendered by exact ray-ellipsoid intersection (vectorised numpy, 2x2 supersampling),
so images, masks and ground truth need no renderer and no data files.
"""

from __future__ import annotations

import numpy as np
import trimesh

from limbscan.dense.views import View
from limbscan.synth.cameras import look_at

CENTER = np.array([3.0, -2.0, 0.0])
AXES = np.array([45.0, 38.0, 110.0])
TARGET = np.array([3.0, -2.0, 50.0])


def _texture(p: np.ndarray, rng_seed: int = 7) -> np.ndarray:
    rng = np.random.default_rng(rng_seed)
    val = np.zeros(len(p))
    for wavelength in (2.5, 4.0, 6.0, 10.0, 18.0):
        for _ in range(4):
            k = rng.normal(size=3)
            k *= 2 * np.pi / wavelength / np.linalg.norm(k)
            val += np.sin(p @ k + rng.uniform(0, 2 * np.pi)) * (wavelength ** 0.3)
    val = (val - val.min()) / max(np.ptp(val), 1e-9) if len(val) else val
    return val


def render(K: np.ndarray, R: np.ndarray, t: np.ndarray, w: int, h: int, ss: int = 2
           ) -> tuple[np.ndarray, np.ndarray]:
    """Grey image (uint8) and object mask of the ellipsoid."""
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    us, vs = np.meshgrid(np.arange(w), np.arange(h))
    img = np.zeros((h, w))
    cover = np.zeros((h, w))
    C = -R.T @ t
    Kinv = np.linalg.inv(K)
    light = np.array([0.3, -0.4, 0.85])
    light /= np.linalg.norm(light)
    for du in offs:
        for dv in offs:
            pix = np.stack([us + du, vs + dv, np.ones_like(us, dtype=float)], -1).reshape(-1, 3)
            d = (pix @ Kinv.T) @ R  # world ray directions
            o = (C - CENTER) / AXES
            dd = d / AXES
            a = (dd * dd).sum(1)
            b = 2 * (dd @ o)
            c = o @ o - 1.0
            disc = b * b - 4 * a * c
            hit = disc > 0
            s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
            p = C + s[:, None] * d
            hit &= p[:, 2] >= 0.0
            n = (p - CENTER) / AXES**2
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
            tex = np.zeros(len(p))
            tex[hit] = _texture(p[hit])
            bg = 30.0 + 20.0 * ((us + vs) % 7).reshape(-1) / 7
            val = np.where(hit, (0.15 + 0.85 * tex) * shade * 235.0, bg)
            img += val.reshape(h, w)
            cover += hit.reshape(h, w)
    img /= ss * ss
    mask = cover / (ss * ss) >= 0.5
    return np.clip(img, 0, 255).astype(np.uint8), mask


def scene_views(w: int = 320, h: int = 240, f: float = 330.0, per_ring: int = 16,
                elevations: tuple[float, ...] = (10.0, 35.0, 62.0), dist: float = 430.0) -> list[View]:
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    target = TARGET.copy()
    views = []
    for ei, el in enumerate(elevations):
        for k in range(per_ring):
            az = 2 * np.pi * (k + 0.5 * ei) / per_ring
            e = np.radians(el)
            c = target + dist * np.array([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)])
            R, t = look_at(c, target)
            img, mask = render(K, R, t, w, h)
            views.append(View(f"v{ei}_{k:02d}", img, mask, K.copy(), R, t))
    return views


def ground_truth_mesh() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=6)
    m.vertices = m.vertices * AXES + CENTER
    return m.slice_plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
