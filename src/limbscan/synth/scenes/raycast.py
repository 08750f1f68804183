"""A small rendered test scene for the `sfm` stage (tests, ``bench_sfm.py --test-scene``).

A limb-like solid of revolution on a flat base, both with a 3-D solid noise texture
(so no UV mapping is needed), ray-cast with trimesh/embree at a low resolution
from cameras on rings around the limb. Everything is in the marker frame (mm,
base plane z = 0). The helpers write the upstream stage folders (01_frames,
02_masks, 03_markers) the way stages A-C will, so the `sfm` stage can run on them;
the marker corners of 03_markers are virtual tags on the base, observed with 0.1 px
noise from the true poses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from limbscan.inputs import CameraIntrinsics
from limbscan.markers.dictionary import square_points
from limbscan.records import MarkerMapRecord, MarkerPose, TagObservation, TagPose
from limbscan.scanfolder import ScanFolder, frame_name
from limbscan.synth.cameras import look_at

WIDTH, HEIGHT = 480, 270
FX = FY = 420.0
CX, CY = (WIDTH - 1) / 2.0, (HEIGHT - 1) / 2.0
CAMERA_YAML = (f"model: PINHOLE\nwidth: {WIDTH}\nheight: {HEIGHT}\nfx: {FX}\nfy: {FY}\n"
               f"cx: {CX}\ncy: {CY}\n")


def limb_mesh(radius: float = 45.0, height: float = 150.0) -> trimesh.Trimesh:
    """A watertight tapered limb with a rounded distal end, standing on z = 0."""
    zs = np.linspace(0.0, height, 40)
    taper = radius * (1.0 - 0.25 * zs / height)
    cap = np.linspace(0.0, np.pi / 2, 12)[1:]
    r_top = taper[-1]
    profile_r = np.concatenate([[0.0], taper, r_top * np.cos(cap)])
    profile_z = np.concatenate([[0.0], zs, height + 0.8 * r_top * np.sin(cap)])
    profile_r[-1] = 0.0
    linestring = np.column_stack([profile_r, profile_z])
    mesh = trimesh.creation.revolve(linestring, sections=64)
    mesh.fix_normals()
    return mesh


def base_mesh(radius: float = 150.0) -> trimesh.Trimesh:
    base = trimesh.creation.cylinder(radius=radius, height=2.0, sections=64)
    base.apply_translation([0.0, 0.0, -1.0])
    return base


def _lattice(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float64) / 65535.0


def solid_noise(points: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1] with lattice spacing ``scale`` (mm)."""
    p = points / scale
    i0 = np.floor(p).astype(np.int64)
    f = p - i0
    f = f * f * (3.0 - 2.0 * f)
    out = np.zeros(len(points))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                v = _lattice(i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed)
                out += wx * wy * wz * v
    return out


def texture(points: np.ndarray, seed: int) -> np.ndarray:
    t = (solid_noise(points, 9.0, seed) + 0.6 * solid_noise(points, 4.0, seed + 1)
         + 0.35 * solid_noise(points, 2.0, seed + 2))
    t = (t - t.mean()) / (t.std() + 1e-9)
    return np.clip(0.5 + 0.22 * t, 0.0, 1.0)


@dataclass
class Scene:
    limb: trimesh.Trimesh
    base: trimesh.Trimesh
    seed: int = 0

    def render(self, R: np.ndarray, t: np.ndarray, supersample: int = 2
               ) -> tuple[np.ndarray, np.ndarray]:
        """Grey image (uint8) and object mask (255 on limb and base) for one camera."""
        s = supersample
        w, h = WIDTH * s, HEIGHT * s
        u, v = np.meshgrid((np.arange(w) + 0.5) / s - 0.5, (np.arange(h) + 0.5) / s - 0.5)
        d_cam = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], -1).reshape(-1, 3)
        d_world = d_cam @ R
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        centre = -R.T @ t
        origins = np.broadcast_to(centre, d_world.shape)
        both: trimesh.Trimesh = trimesh.util.concatenate([self.limb, self.base])  # type: ignore[assignment]
        n_limb = len(self.limb.faces)
        locs, rays, tris = both.ray.intersects_location(origins, d_world, multiple_hits=False)
        grey: np.ndarray = np.full(len(d_world), 0.08)
        obj: np.ndarray = np.zeros(len(d_world))
        if len(rays):
            normals = both.face_normals[tris]
            light = np.array([0.3, -0.4, 0.85])
            light /= np.linalg.norm(light)
            shade = 0.55 + 0.45 * np.abs(normals @ light)
            seed = np.where(tris < n_limb, self.seed, self.seed + 17)
            tex = np.where(seed == self.seed, texture(locs, self.seed), texture(locs, self.seed + 17))
            grey[rays] = tex * shade
            obj[rays] = 1.0
        img: np.ndarray = grey.reshape(h, w)
        msk: np.ndarray = obj.reshape(h, w)
        img = cv2.resize(img, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
        msk = cv2.resize(msk, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
        return (np.clip(img * 255.0, 0, 255).astype(np.uint8),
                np.where(msk > 0.5, 255, 0).astype(np.uint8))


def ring_cameras(n_per_ring: int = 10, elevations_deg: tuple[float, ...] = (20.0, 45.0),
                 distance: float = 380.0, target_z: float = 75.0,
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cameras on rings around the limb, ordered ring by ring like a video."""
    target = np.array([0.0, 0.0, target_z])
    out = []
    for k, elev in enumerate(elevations_deg):
        e = np.radians(elev)
        for i in range(n_per_ring):
            a = 2 * np.pi * (i + 0.5 * k) / n_per_ring
            c = target + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a),
                                              np.sin(e)])
            out.append(look_at(c, target))
    return out


def perturb(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, pos_mm: float = 0.3,
            rot_deg: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Marker-map-like pose noise: ~pos_mm on the centre, ~rot_deg on the rotation."""
    dR = cv2.Rodrigues(rng.normal(0.0, np.radians(rot_deg), 3))[0]
    c = -R.T @ t + rng.normal(0.0, pos_mm, 3)
    R2 = dR @ R
    return R2, -R2 @ c


def marker_corners(n_tags: int = 16, ring_mm: float = 115.0, size_mm: float = 20.0
                   ) -> dict[int, np.ndarray]:
    """Virtual tags on the base plane (z = 0) for stage D's corner observations: id ->
    4x3 corners (mm). They are not drawn; only their coordinates are written."""
    out = {}
    h = size_mm / 2.0
    for i in range(n_tags):
        a = 2 * np.pi * i / n_tags
        c = ring_mm * np.array([np.cos(a), np.sin(a)])
        u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        xy = [c - h * u + h * v, c + h * u + h * v, c + h * u - h * v, c - h * u - h * v]
        out[i] = np.column_stack([np.array(xy), np.zeros(4)])
    return out


def observe_corners(R: np.ndarray, t: np.ndarray, corners: dict[int, np.ndarray],
                    rng: np.random.Generator, noise_px: float = 0.1) -> dict[int, TagObservation]:
    """The tags a camera at (R, t) sees whole, as stage C's observations."""
    K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
    out: dict[int, TagObservation] = {}
    for i, X in corners.items():
        xc = X @ R.T + t
        if np.any(xc[:, 2] <= 0):
            continue
        uv = xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        if np.all((uv >= 0) & (uv <= [WIDTH - 1, HEIGHT - 1])):
            out[i] = TagObservation(uv + rng.normal(0.0, noise_px, uv.shape), noise_px)
    return out


def write_scan(root: Path, cameras: list[tuple[np.ndarray, np.ndarray]], scene: Scene,
               noise_seed: int = 1, blank_masks: tuple[int, ...] = (),
               marker_poses: list[tuple[np.ndarray, np.ndarray]] | None = None,
               ) -> tuple[Path, ScanFolder]:
    """Write a scan folder and the finished 01_frames/02_masks/03_markers for it.

    Returns the input folder and the ScanFolder (work folder ``root/work``)."""
    inp = root / "scan"
    inp.mkdir(parents=True, exist_ok=True)
    (inp / "camera.yaml").write_text(CAMERA_YAML)
    (inp / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42")  # never decoded by `sfm`
    scan = ScanFolder(inp, root / "work")
    scan.create()
    scan.frames_dir.mkdir(parents=True, exist_ok=True)
    scan.masks_dir.mkdir(parents=True, exist_ok=True)
    scan.marker_cameras.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(noise_seed)
    frames: dict[str, MarkerPose] = {}
    observed: dict[str, dict[int, TagObservation]] = {}
    truth = []
    tags = marker_corners()
    tag_map = {i: _tag_pose(X + np.column_stack([rng.normal(0.0, 0.02, (4, 2)), np.zeros(4)]))
               for i, X in tags.items()}
    poses = marker_poses if marker_poses is not None else cameras
    for i, ((R, t), (Rm, tm)) in enumerate(zip(cameras, poses, strict=True)):
        img, msk = scene.render(R, t)
        name = frame_name(i * 10)
        cv2.imwrite(str(scan.frames_dir / name), img)
        if i in blank_masks:
            msk[:] = 0
        cv2.imwrite(str(scan.mask_path(name)), msk)
        Rn, tn = perturb(Rm, tm, rng)
        frames[name] = MarkerPose(Rn, tn, n_tags=8, rms_px=0.3)
        seen = observe_corners(R, t, tags, rng)
        if seen:
            observed[name] = seen
        truth.append({"index": i * 10, "R": R.tolist(), "t": t.tolist()})
    scan.save_frames_camera(CameraIntrinsics("PINHOLE", WIDTH, HEIGHT, FX, FY, CX, CY))
    scan.save_marker_poses(frames)
    scan.save_marker_map(MarkerMapRecord(20.0, tag_map))
    scan.save_marker_observations(observed)
    (root / "truth.json").write_text(json.dumps({"frames": truth}))
    return inp, scan


def _tag_pose(corners: np.ndarray) -> TagPose:
    """A tag's pose (tag frame -> world) from its four world corners (a rigid fit)."""
    from scipy.spatial.transform import Rotation

    local = square_points(20.0)
    rot, _ = Rotation.align_vectors(corners - corners.mean(axis=0), local - local.mean(axis=0))
    R = rot.as_matrix()
    return TagPose(corners, R, corners.mean(axis=0) - R @ local.mean(axis=0))
