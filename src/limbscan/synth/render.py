"""Headless OpenGL rendering (moderngl, EGL; Mesa llvmpipe on a CPU) of the synthetic scene.

The projection is built from OpenCV intrinsics, so a world point X lands exactly at
``K (R X + t)`` in OpenCV pixel coordinates (pixel centres at integers). Colour is
rendered with 4x MSAA; an object-id pass without antialiasing gives the masks.
"""

from __future__ import annotations

import logging
import math
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from limbscan import srgb
from limbscan.errors import MissingToolError
from limbscan.synth import markers_base as mb
from limbscan.synth import texture as tx
from limbscan.synth.phantoms import Phantom

log = logging.getLogger(__name__)

ID_BACKGROUND, ID_BASE, ID_LIMB = 0, 1, 2
NEAR_MM, FAR_MM = 20.0, 20000.0
ANISOTROPY = 1.0

_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec2 v_uv;
void main() {
    v_pos = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""

_FRAGMENT = """
#version 330
uniform sampler2D tex;
uniform int mode;
uniform float tile_mm;
uniform vec3 sun_dir;
uniform vec3 fill_dir;
uniform float ambient;
in vec3 v_pos;
in vec3 v_normal;
in vec2 v_uv;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    vec3 col;
    if (mode == 0) {
        col = texture(tex, v_uv).rgb;
    } else {
        vec3 w = pow(abs(n), vec3(4.0));
        w /= (w.x + w.y + w.z);
        vec3 cx = texture(tex, v_pos.yz / tile_mm + vec2(0.13, 0.29)).rgb;
        vec3 cy = texture(tex, v_pos.xz / tile_mm + vec2(0.37, 0.61)).rgb;
        vec3 cz = texture(tex, v_pos.xy / tile_mm + vec2(0.71, 0.53)).rgb;
        col = cx * w.x + cy * w.y + cz * w.z;
    }
    vec3 lin = col;  // textures hold linear light
    float sky = 0.5 + 0.5 * n.z;
    float light = ambient * (0.75 + 0.25 * sky)
                + (1.0 - ambient) * (0.8 * max(dot(n, sun_dir), 0.0) + 0.2 * max(dot(n, fill_dir), 0.0));
    f_color = vec4(lin * light, 1.0);  // linear light; encoded after blur and exposure
}
"""

_ID_FRAGMENT = """
#version 330
uniform float obj_id;
in vec3 v_pos;
in vec3 v_normal;
in vec2 v_uv;
out vec4 f_color;
void main() {
    f_color = vec4(obj_id / 255.0, 0.0, 0.0, 1.0);
}
"""


@dataclass
class Drawable:
    """One object: triangle soup or indexed mesh with per-vertex normal and uv."""

    name: str
    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    faces: np.ndarray | None
    texture: np.ndarray
    mode: int = 0
    """0: uv mapped; 1: triplanar in world millimetres."""
    tile_mm: float = 100.0
    repeat: bool = False
    object_id: int = ID_BACKGROUND


@dataclass
class Scene:
    drawables: list[Drawable] = field(default_factory=list)
    sky: tuple[float, float, float] = (0.78, 0.83, 0.88)


def _flat(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    tris = mesh.triangles.reshape(-1, 3)
    normals = np.repeat(mesh.face_normals, 3, axis=0)
    return tris, normals


def _quad(corners: np.ndarray, normal: tuple[float, float, float]) -> tuple[np.ndarray, ...]:
    """Two triangles over 4 corners (TL, TR, BR, BL) with uv (0,0) at TL."""
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    idx = [0, 1, 2, 0, 2, 3]
    return corners[idx], np.tile(normal, (6, 1)), uv[idx]


def build_scene(phantom: Phantom, layout: mb.MarkerLayout, seed: int, texels_per_mm: float = 8.0,
                tone: int | None = None) -> Scene:
    """Limb (skin texture), printed marker plate, textured ground, clutter and a far backdrop."""
    scene = Scene()
    rng_tone = np.random.default_rng([seed, 1, zlib.crc32(phantom.name.encode())])
    tone_idx = int(rng_tone.integers(len(tx.SKIN_TONES))) if tone is None else tone
    limb_tile = 256.0
    size = int(2 ** round(math.log2(limb_tile * texels_per_mm)))
    skin = tx.skin_texture(np.random.default_rng([seed, 2]), size, size / limb_tile, tx.SKIN_TONES[tone_idx])
    m = phantom.mesh
    scene.drawables.append(Drawable("limb", np.asarray(m.vertices), np.asarray(m.vertex_normals),
                                    np.zeros((len(m.vertices), 2)), np.asarray(m.faces), skin,
                                    mode=1, tile_mm=limb_tile, repeat=True, object_id=ID_LIMB))
    # plate top with the printed lines
    plate_px = int(min(4096, 2 ** math.ceil(math.log2(2 * mb.PLATE_HALF_MM * texels_per_mm * 0.5))))
    plate_img = mb.plate_texture(np.random.default_rng([seed, 3]), plate_px)
    h, z = mb.PLATE_HALF_MM, mb.PLATE_Z_MM
    top = np.array([[-h, h, z], [h, h, z], [h, -h, z], [-h, -h, z]])
    p, n, uv = _quad(top, (0.0, 0.0, 1.0))
    scene.drawables.append(Drawable("plate", p, n, uv, None, plate_img, object_id=ID_BASE))
    box = trimesh.creation.box(extents=[2 * h, 2 * h, mb.PLATE_THICKNESS_MM - 0.05])
    box.apply_translation([0, 0, z - 0.05 - (mb.PLATE_THICKNESS_MM - 0.05) / 2])
    p, n = _flat(box)
    edge_tex = np.full((4, 4, 3), 60, np.uint8)
    scene.drawables.append(Drawable("plate-sides", p, n, np.zeros((len(p), 2)), None, edge_tex,
                                    object_id=ID_BASE))
    # markers
    corners = layout.corners()
    for mid in layout.ids:
        img, side = mb.marker_image(layout, mid)
        c = corners[mid]
        centre = c.mean(axis=0)
        scale = side / layout.size_mm
        quad = centre + (c - centre) * scale
        p, n, uv = _quad(quad, (0.0, 0.0, 1.0))
        scene.drawables.append(Drawable(f"marker-{mid}", p, n, uv, None,
                                        np.repeat(img[..., None], 3, axis=-1), object_id=ID_BASE))
    # ground
    g = 4000.0
    gz = z - mb.PLATE_THICKNESS_MM
    ground = np.array([[-g, g, gz], [g, g, gz], [g, -g, gz], [-g, -g, gz]])
    p, n, uv = _quad(ground, (0.0, 0.0, 1.0))
    ground_tex = tx.ground_texture(np.random.default_rng([seed, 4]), 2048, 2048 / 700.0)
    scene.drawables.append(Drawable("ground", p, n, uv, None, ground_tex, mode=1, tile_mm=700.0,
                                    repeat=True))
    # clutter outside the camera rings
    rng = np.random.default_rng([seed, 5])
    for k in range(14):
        r = rng.uniform(750, 1600)
        a = 2 * math.pi * k / 14 + rng.uniform(-0.15, 0.15)
        if rng.random() < 0.6:
            ext = rng.uniform([150, 150, 80], [500, 500, 700])
            obj = trimesh.creation.box(extents=ext)
            obj.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), [0, 0, 1]))
            obj.apply_translation([0, 0, ext[2] / 2])
        else:
            hh = rng.uniform(100, 900)
            obj = trimesh.creation.cylinder(radius=rng.uniform(60, 220), height=hh, sections=48)
            obj.apply_translation([0, 0, hh / 2])
        obj.apply_translation([r * math.cos(a), r * math.sin(a), gz])
        p, n = _flat(obj)
        tile = float(rng.uniform(150, 600))
        tex = tx.clutter_texture(rng, 512, 512 / tile, tx.random_colours(rng, 4))
        scene.drawables.append(Drawable(f"clutter-{k}", p, n, np.zeros((len(p), 2)), None, tex, mode=1,
                                        tile_mm=tile, repeat=True))
    # backdrop: walls / hedges far away
    wall = trimesh.creation.cylinder(radius=3500.0, height=3000.0, sections=96)
    wall.apply_translation([0, 0, gz + 1500.0])
    wall.invert()
    p, n = _flat(wall)
    keep = np.abs(n[:, 2]) < 0.5
    tex = tx.clutter_texture(rng, 1024, 1024 / 2000.0, tx.random_colours(rng, 5))
    scene.drawables.append(Drawable("backdrop", p[keep], n[keep], np.zeros((int(keep.sum()), 2)), None,
                                    tex, mode=1, tile_mm=2000.0, repeat=True))
    return scene


def gl_projection(K: np.ndarray, width: int, height: int, near: float = NEAR_MM,
                  far: float = FAR_MM) -> np.ndarray:
    """Clip matrix acting on OpenCV camera coordinates (x right, y down, z forward).

    The result is meant for a framebuffer read back bottom-up and flipped, so that
    pixel (u, v) of the flipped image has its centre at OpenCV coordinates (u, v)."""
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[0, 1] = 2 * s / width
    P[0, 2] = 2 * (cx + 0.5) / width - 1.0
    P[1, 1] = -2 * fy / height
    P[1, 2] = 1.0 - 2 * (cy + 0.5) / height
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def create_context() -> Any:
    import moderngl

    try:
        return moderngl.create_standalone_context(backend="egl")  # type: ignore[arg-type]
    except Exception as exc:
        raise MissingToolError(f"no headless OpenGL context (EGL): {' '.join(str(exc).split())[:160]}",
                               "install Mesa EGL: apt-get install libegl1 libgl1 libegl-mesa0 "
                               "libgl1-mesa-dri (scripts/setup.sh does this)") from exc


class Renderer:
    """Renders a :class:`Scene` at a fixed size; one GL context per renderer."""

    def __init__(self, scene: Scene, width: int, height: int, samples: int = 4) -> None:
        import moderngl

        self.width, self.height = width, height
        self.scene = scene
        ctx = create_context()
        self.ctx = ctx
        self.prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.id_prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_ID_FRAGMENT)
        sun = np.array([0.45, -0.35, 0.82])
        fill = np.array([-0.6, 0.5, 0.4])
        self.prog["sun_dir"].value = tuple(sun / np.linalg.norm(sun))
        self.prog["fill_dir"].value = tuple(fill / np.linalg.norm(fill))
        self.prog["ambient"].value = 0.55
        self.items: list[tuple[Drawable, Any, Any, Any]] = []
        for d in scene.drawables:
            data = np.hstack([d.positions, d.normals, d.uvs]).astype("f4")
            vbo = ctx.buffer(data.tobytes())
            ibo = ctx.buffer(d.faces.astype("i4").tobytes()) if d.faces is not None else None
            fmt = (vbo, "3f 3f 2f", "in_pos", "in_normal", "in_uv")
            vao = ctx.vertex_array(self.prog, [fmt], index_buffer=ibo)
            id_vao = ctx.vertex_array(self.id_prog, [(vbo, "3f 20x", "in_pos")], index_buffer=ibo)
            img = np.ascontiguousarray(srgb.to_linear(d.texture).astype("f2"))
            tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), dtype="f2")
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            tex.anisotropy = ANISOTROPY
            tex.repeat_x = tex.repeat_y = d.repeat
            self.items.append((d, vao, id_vao, tex))
        self.fbo = ctx.framebuffer(
            color_attachments=[ctx.renderbuffer((width, height), 4, samples=samples, dtype="f2")],
            depth_attachment=ctx.depth_renderbuffer((width, height), samples=samples))
        self.resolved = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4, dtype="f2")])
        self.id_fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((width, height), 4)],
                                      depth_attachment=ctx.depth_renderbuffer((width, height)))

    def _mvp(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> bytes:
        Rt = np.eye(4)
        Rt[:3, :3], Rt[:3, 3] = R, t
        mvp = gl_projection(K, self.width, self.height) @ Rt
        return mvp.T.astype("f4").tobytes()

    def render(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """An (H, W, 3) uint8 RGB image (sRGB-encoded :meth:`render_linear`)."""
        return srgb.to_srgb8(self.render_linear(K, R, t))

    def render_linear(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """An (H, W, 3) float32 RGB image in linear light (texture filtering and the
        multisample resolve happen in linear light, as a lens blurs)."""
        import moderngl

        mvp = self._mvp(K, R, t)
        self.fbo.use()
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        sky = srgb.to_linear(np.asarray(self.scene.sky, np.float64) * 255.0)
        self.fbo.clear(*map(float, sky), 1.0, depth=1.0)
        self.prog["mvp"].write(mvp)
        for d, vao, _, tex in self.items:
            tex.use(0)
            self.prog["mode"].value = d.mode
            self.prog["tile_mm"].value = d.tile_mm
            vao.render(moderngl.TRIANGLES)
        self.ctx.copy_framebuffer(self.resolved, self.fbo)
        raw = self.resolved.read(components=3, alignment=1, dtype="f2")
        img = np.frombuffer(raw, np.float16).reshape(self.height, self.width, 3)
        return np.ascontiguousarray(img[::-1], dtype=np.float32)

    def render_ids(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """An (H, W) uint8 image of object ids (ID_BACKGROUND, ID_BASE, ID_LIMB)."""
        import moderngl

        self.id_fbo.use()
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.id_fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        self.id_prog["mvp"].write(self._mvp(K, R, t))
        for d, _, id_vao, _ in self.items:
            self.id_prog["obj_id"].value = float(d.object_id)
            id_vao.render(moderngl.TRIANGLES)
        raw = self.id_fbo.read(components=1, alignment=1)
        img = np.frombuffer(raw, np.uint8).reshape(self.height, self.width)
        return np.ascontiguousarray(img[::-1])

    def release(self) -> None:
        self.ctx.release()
