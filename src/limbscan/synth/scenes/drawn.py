"""A small procedural scene with exact masks, for tests and benchmarks of stages A and B.

Not a substitute for ``limbscan synth`` (which renders real limb meshes): a textured
ground, a square base board with a ring of ArUco markers and black lines, a convex
limb-like body (truncated cone with a domed end) standing on the board, and a red box
on the ground as a salient distractor. Images are drawn with OpenCV (homographies for
the planes, a convex hull for the body) so the object mask is exact; frames can be
motion-blurred to test frame selection.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from limbscan.synth.cameras import look_at
from limbscan.tools import find_tool


@dataclass(frozen=True)
class Scene:
    width: int = 640
    height: int = 480
    focal: float = 560.0
    dictionary: str = "DICT_4X4_50"
    n_markers: int = 12
    marker_mm: float = 30.0
    board_mm: float = 300.0
    marker_ring_mm: float = 112.0
    limb_r0: float = 60.0
    limb_r1: float = 42.0
    limb_h: float = 200.0
    seed: int = 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal, 0, (self.width - 1) / 2],
                         [0, self.focal, (self.height - 1) / 2], [0, 0, 1.0]])


ORBIT_TARGET = (0.0, 0.0, 80.0)
"""The point the :func:`orbit` cameras look at (mm): the body's middle."""


def orbit_centre(azimuth_deg: float, elevation_deg: float, distance: float,
                 target: tuple[float, float, float] = ORBIT_TARGET) -> np.ndarray:
    """Centre of a camera orbiting ``target`` at ``distance``; place it with
    :func:`limbscan.synth.cameras.look_at` (``look_at(orbit_centre(...), target)``)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    tgt = np.asarray(target, float)
    return tgt + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _ground_texture(seed: int, size: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise: np.ndarray = rng.random((size // 8, size // 8)).astype(np.float32)
    noise = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 1.5)
    v = 0.6 * noise + 0.4 * fine
    tex = np.stack([70 + 60 * v, 90 + 70 * v, 80 + 50 * v], axis=-1)
    return np.clip(tex, 0, 255).astype(np.uint8)


def _board_texture(scene: Scene, px_per_mm: float) -> np.ndarray:
    n = round(scene.board_mm * px_per_mm)
    tex = np.full((n, n, 3), (222, 228, 232), np.uint8)
    rng = np.random.default_rng(scene.seed + 1)
    for _ in range(14):
        p1 = tuple(int(v) for v in rng.integers(0, n, 2))
        p2 = tuple(int(v) for v in rng.integers(0, n, 2))
        cv2.line(tex, p1, p2, (30, 30, 30), max(1, int(px_per_mm * 1.2)), cv2.LINE_AA)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, scene.dictionary))
    m = round(scene.marker_mm * px_per_mm)
    quiet = round(scene.marker_mm * 0.25 * px_per_mm)
    for i, (x, y) in enumerate(marker_centres(scene)):
        img = cv2.aruco.generateImageMarker(d, i, m)
        cx, cy = (x + scene.board_mm / 2) * px_per_mm, (scene.board_mm / 2 - y) * px_per_mm
        x0, y0 = round(cx - m / 2), round(cy - m / 2)
        cv2.rectangle(tex, (x0 - quiet, y0 - quiet), (x0 + m + quiet, y0 + m + quiet),
                      (255, 255, 255), -1)
        tex[y0:y0 + m, x0:x0 + m] = img[..., None]
    return tex


def marker_centres(scene: Scene) -> list[tuple[float, float]]:
    """Marker centres (mm, board plane), a ring around the limb."""
    angles = np.linspace(0, 2 * np.pi, scene.n_markers, endpoint=False)
    return [(scene.marker_ring_mm * float(np.cos(a)), scene.marker_ring_mm * float(np.sin(a)))
            for a in angles]


def _plane_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, origin_mm: tuple[float, float],
                      mm_per_px: float, flip_y: bool, z: float = 0.0) -> np.ndarray:
    # texture pixel (u, v) -> world (x0 + u*s, y0 -/+ v*s, z)
    x0, y0 = origin_mm
    sy = -mm_per_px if flip_y else mm_per_px
    S = np.array([[mm_per_px, 0, x0], [0, sy, y0], [0, 0, 1.0]])
    M = np.column_stack([R[:, 0], R[:, 1], R[:, 2] * z + t])
    return np.asarray(K @ M @ S)


class SceneRenderer:
    """Render views of one :class:`Scene`: ``render(R, t) -> (bgr, object mask)``."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.ground = _ground_texture(scene.seed)
        self.ground_mm = 3000.0
        self.px_per_mm = 2.0
        self.board = _board_texture(scene, self.px_per_mm)
        rng = np.random.default_rng(scene.seed + 2)
        # Body surface samples: truncated cone + dome, with painted tones.
        rings, segs = 48, 96
        pts, normals = [], []
        slope = (scene.limb_r0 - scene.limb_r1) / scene.limb_h
        for i in range(rings + 1):
            z = scene.limb_h * i / rings
            r = scene.limb_r0 - slope * z
            for j in range(segs):
                a = 2 * np.pi * j / segs
                pts.append((r * np.cos(a), r * np.sin(a), z))
                nrm = np.array([np.cos(a), np.sin(a), slope])
                normals.append(nrm / np.linalg.norm(nrm))
        for i in range(1, 16):
            phi = (np.pi / 2) * i / 16
            for j in range(segs):
                a = 2 * np.pi * j / segs
                r = scene.limb_r1 * np.cos(phi)
                zz = scene.limb_h + 0.8 * scene.limb_r1 * np.sin(phi)
                pts.append((r * np.cos(a), r * np.sin(a), zz))
                nrm = np.array([np.cos(phi) * np.cos(a), np.cos(phi) * np.sin(a), np.sin(phi)])
                normals.append(nrm)
        self.body = np.asarray(pts)
        self.body_n = np.asarray(normals)
        tones = np.array([[140, 170, 215], [120, 150, 200], [150, 185, 225], [110, 135, 180]], float)
        self.body_c = tones[rng.integers(0, len(tones), len(self.body))]
        # A red box on the ground, away from the base.
        bx, by, bs = 700.0, -650.0, 90.0
        self.box = np.array([[bx + dx, by + dy, dz] for dx in (0, bs) for dy in (0, bs)
                             for dz in (0, bs)])

    def _project(self, P: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Xc = P @ R.T + t
        uv = Xc @ self.scene.K.T
        return uv[:, :2] / uv[:, 2:3], Xc[:, 2]

    def render(self, R: np.ndarray, t: np.ndarray, blur_px: float = 0.0, blur_angle_deg: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray]:
        sc = self.scene
        W, H, K = sc.width, sc.height, sc.K
        # Ground below the board (sky where the rays miss it).
        gs = self.ground_mm / self.ground.shape[0]
        Hg = _plane_homography(K, R, t, (-self.ground_mm / 2, self.ground_mm / 2), gs, True,
                               z=-2.0)
        img = cv2.warpPerspective(self.ground, Hg, (W, H), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T @ R
        C = -R.T @ t
        hits = rays[..., 2] < -1e-9
        dist = np.where(hits, (C[2] + 2.0) / np.maximum(-rays[..., 2], 1e-9), np.inf)
        far = ~hits | (dist * np.linalg.norm(rays, axis=-1) > 2.5 * self.ground_mm)
        img[far] = (205, 190, 175)
        # Board.
        bs = 1.0 / self.px_per_mm
        Hb = _plane_homography(K, R, t, (-sc.board_mm / 2, sc.board_mm / 2), bs, True)
        board = cv2.warpPerspective(self.board, Hb, (W, H), flags=cv2.INTER_LINEAR)
        bmask = cv2.warpPerspective(np.full(self.board.shape[:2], 255, np.uint8), Hb, (W, H),
                                    flags=cv2.INTER_LINEAR)
        a = (bmask.astype(np.float32) / 255.0)[..., None]
        img = (img * (1 - a) + board * a).astype(np.uint8)
        mask = np.where(bmask >= 128, 255, 0).astype(np.uint8)
        # Distractor box (drawn by faces, far to near).
        uvb, _ = self._project(self.box, R, t)
        hull = cv2.convexHull(uvb.astype(np.float32)).reshape(-1, 2)
        cv2.fillConvexPoly(img, np.round(hull * 16).astype(np.int32), (40, 40, 200),
                           cv2.LINE_AA, shift=4)
        # Body: hull as silhouette, then shaded splats far to near.
        uv, depth = self._project(self.body, R, t)
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)
        cv2.fillConvexPoly(img, np.round(hull * 16).astype(np.int32), (130, 160, 205),
                           cv2.LINE_AA, shift=4)
        body_mask = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(body_mask, np.round(hull * 16).astype(np.int32), 255, cv2.LINE_AA,
                           shift=4)
        view = (self.body - C)
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        front = np.einsum("ij,ij->i", self.body_n, view) < 0
        light = np.array([0.3, -0.4, 0.87])
        shade = 0.55 + 0.45 * np.clip(self.body_n @ light, 0, 1)
        order = np.argsort(-depth)
        pre = img.copy()
        for i in order:
            if not front[i]:
                continue
            r = max(1, round(sc.focal * 3.2 / depth[i]))
            col = tuple(float(c) for c in self.body_c[i] * shade[i])
            cv2.circle(img, (round(uv[i, 0]), round(uv[i, 1])), r, col, -1)
        # Splats may spill over the silhouette: keep them inside it (anti-aliased edge).
        a = (body_mask.astype(np.float32) / 255.0)[..., None]
        img = (pre * (1 - a) + img * a).astype(np.uint8)
        mask = np.where(body_mask >= 128, 255, mask).astype(np.uint8)
        if blur_px > 0:
            img = motion_blur(img, blur_px, blur_angle_deg)
        return img, mask


def motion_blur(img: np.ndarray, length_px: float, angle_deg: float) -> np.ndarray:
    n = max(3, round(length_px) | 1)
    k: np.ndarray = np.zeros((n, n), np.float32)
    k[n // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), angle_deg, 1.0)
    kr = np.asarray(cv2.warpAffine(k, rot, (n, n)), np.float32)
    return np.asarray(cv2.filter2D(img, -1, kr / float(kr.sum())))


def orbit(n: int, elevation_deg: float = 30.0, distance: float = 750.0, turns: float = 1.0
          ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` camera poses on a circle around the scene."""
    target = np.asarray(ORBIT_TARGET, float)
    return [look_at(orbit_centre(360.0 * turns * i / n, elevation_deg + 6.0 * np.sin(2 * np.pi * i / n),
                                 distance), target) for i in range(n)]


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float, size: tuple[int, int],
                extra: list[str] | None = None) -> None:
    """Encode BGR frames to an H.264 mp4 through ffmpeg (``extra``: more output options)."""
    ffmpeg = find_tool("ffmpeg")
    w, h = size
    argv = [str(ffmpeg), "-nostdin", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "bgr24",
            "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-c:v", "libx264", "-preset", "veryfast",
            "-crf", "16", "-pix_fmt", "yuv420p", *(extra or []), str(path)]
    proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    if proc.stdin is None:
        raise RuntimeError("ffmpeg stdin was not opened")
    for f in frames:
        proc.stdin.write(np.ascontiguousarray(f).tobytes())
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"ffmpeg failed: {err.decode(errors='replace')[-300:]}")


def camera_yaml_text(scene: Scene) -> str:
    K = scene.K
    return (f"model: PINHOLE\nwidth: {scene.width}\nheight: {scene.height}\n"
            f"fx: {K[0, 0]}\nfy: {K[1, 1]}\ncx: {K[0, 2]}\ncy: {K[1, 2]}\n")


def scan_yaml_text(scene: Scene) -> str:
    return f"markers:\n  dictionary: {scene.dictionary}\n  size_mm: {scene.marker_mm}\n"
