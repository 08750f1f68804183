"""Limb phantoms: closed surfaces in millimetres standing on the base plane z = 0.

The parametric phantoms are solids of revolution with elliptical cross-sections:
a body ``0 <= z <= body_mm`` whose mean radius follows
``rho(z) = r_base + (r_top - r_base) * (z / body_mm) ** power`` and a distal
half-ellipsoid cap that meets the body tangentially. The ischial phantom carries
an inward dent (an undercut: the radius shrinks and grows again along z on one
side). Every parametric phantom has a closed-form volume (the dent term is a
one-dimensional integral of the continuous surface, evaluated by adaptive
quadrature) that does not depend on the tessellation of the ground-truth mesh.

``mesh:PATH`` phantoms take any STL/PLY/OBJ surface, stand it distal end up,
cut it flat above its open proximal rim and close it onto the base.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from scipy import integrate

from limbscan.errors import InputError

PARAMETRIC = ("tt-conical", "tt-cylindrical", "tf-aqua", "tf-ischial")
"""Names of the built-in parametric phantoms."""

MAX_BASE_RADIUS_MM = 105.0
"""A phantom's footprint must fit inside the inner marker ring."""


@dataclass(frozen=True)
class Dent:
    """An inward dent ``r -> r * (1 - depth * b(z) * w(phi))`` (the ischial seat)."""

    depth: float
    """Relative depth at the dent's centre (0..1)."""
    z_low_mm: float
    """Lower end of the dent along z."""
    z_high_mm: float
    """Upper end of the dent along z."""
    phi_rad: float
    """Azimuth of the dent's centre."""
    sharpness: int
    """Angular width: ``w(phi) = cos((phi - phi0) / 2) ** (2 * sharpness)``."""

    def b(self, z: np.ndarray) -> np.ndarray:
        u = (np.asarray(z, dtype=float) - self.z_low_mm) / (self.z_high_mm - self.z_low_mm)
        out = np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2
        return np.where((u > 0) & (u < 1), out, 0.0)

    def w(self, phi: np.ndarray) -> np.ndarray:
        return np.cos((np.asarray(phi, dtype=float) - self.phi_rad) / 2.0) ** (2 * self.sharpness)

    def w_integrals(self) -> tuple[float, float]:
        """``int_0^2pi w dphi`` and ``int_0^2pi w^2 dphi`` in closed form."""
        k = self.sharpness
        w1 = 2 * math.pi * math.comb(2 * k, k) / 4**k
        w2 = 2 * math.pi * math.comb(4 * k, 2 * k) / 16**k
        return w1, w2


@dataclass(frozen=True)
class ParametricShape:
    """Parameters of a parametric phantom (all lengths in mm)."""

    limb: Literal["TT", "TF"]
    r_base_mm: float
    """Mean radius at the base (z = 0)."""
    r_top_mm: float
    """Mean radius where the body meets the distal cap."""
    body_mm: float
    """Height of the body (base to cap)."""
    cap_mm: float
    """Height of the distal cap above the body."""
    power: float = 1.0
    """Profile exponent (1: truncated cone)."""
    scale_x: float = 1.0
    """Cross-section semi-axis factor along x."""
    scale_y: float = 1.0
    """Cross-section semi-axis factor along y."""
    dent: Dent | None = None

    @property
    def slope(self) -> float:
        """``-d rho / dz`` at the top of the body."""
        return (self.r_base_mm - self.r_top_mm) * self.power / self.body_mm

    def cap_ellipse(self) -> tuple[float, float, float]:
        """(a, c, theta0) of the cap ``rho = a cos th, z = z0 + c sin th`` (th in [theta0, pi/2])
        meeting the body at rho = r_top with the body's slope."""
        r, m, h = self.r_top_mm, self.slope, self.cap_mm
        if abs(m) < 1e-12:
            return r, h, 0.0

        # cap height h = r sin(th0) / (m (1 + sin(th0)))  =>  sin(th0) = q / (1 - q), q = h m / r
        q = h * m / r
        if q >= 0.5:
            raise ValueError(f"cap of {h} mm is too tall for a body ending with slope {m:.3f}")
        th0 = math.asin(q / (1.0 - q))
        a = r / math.cos(th0)
        c = r * math.tan(th0) / (m * math.cos(th0))
        return a, c, th0

    @property
    def height_mm(self) -> float:
        return self.body_mm + self.cap_mm

    def rho(self, z: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(z, dtype=float) / self.body_mm, 0.0, 1.0)
        return self.r_base_mm + (self.r_top_mm - self.r_base_mm) * t**self.power

    def analytic_volume(self) -> float:
        """Volume of the continuous solid (mm^3), independent of any tessellation."""
        r1, r2, p, hb = self.r_base_mm, self.r_top_mm, self.power, self.body_mm
        d = r2 - r1
        body = math.pi * hb * (r1**2 + 2 * r1 * d / (p + 1) + d**2 / (2 * p + 1))
        a, c, th0 = self.cap_ellipse()
        s = math.sin(th0)
        cap = math.pi * a**2 * c * (2.0 / 3.0 - s + s**3 / 3.0)
        volume = (body + cap) * self.scale_x * self.scale_y
        if self.dent is not None:
            dent = self.dent
            w1, w2 = dent.w_integrals()

            def integrand(z: float) -> float:
                b = float(dent.b(np.array(z)))
                rho = float(self.rho(np.array(z)))
                return 0.5 * rho**2 * (-2.0 * dent.depth * b * w1 + dent.depth**2 * b**2 * w2)

            extra, _ = integrate.quad(integrand, dent.z_low_mm, dent.z_high_mm,
                                      epsabs=1e-9, epsrel=1e-13, limit=200)
            volume += extra * self.scale_x * self.scale_y
        return volume

    def volume_below(self, z_cut: float) -> float:
        """Volume of the continuous solid between the base and the plane z = ``z_cut`` (mm^3)."""
        zc = min(max(z_cut, 0.0), self.height_mm)
        r1, p, hb = self.r_base_mm, self.power, self.body_mm
        d = self.r_top_mm - r1
        zb = min(zc, hb)
        t = zb / hb
        body = math.pi * (r1**2 * zb + 2 * r1 * d * hb * t ** (p + 1) / (p + 1)
                          + d**2 * hb * t ** (2 * p + 1) / (2 * p + 1))
        cap = 0.0
        if zc > hb:
            a, c, th0 = self.cap_ellipse()
            z0 = hb - c * math.sin(th0)
            s0, s1 = math.sin(th0), min(1.0, (zc - z0) / c)
            cap = math.pi * a**2 * c * ((s1 - s1**3 / 3) - (s0 - s0**3 / 3))
        volume = (body + cap) * self.scale_x * self.scale_y
        if self.dent is not None and zc > self.dent.z_low_mm:
            dent = self.dent
            w1, w2 = dent.w_integrals()

            def integrand(z: float) -> float:
                b = float(dent.b(np.array(z)))
                rho = float(self.rho(np.array(z)))
                return 0.5 * rho**2 * (-2.0 * dent.depth * b * w1 + dent.depth**2 * b**2 * w2)

            extra, _ = integrate.quad(integrand, dent.z_low_mm, min(zc, dent.z_high_mm),
                                      epsabs=1e-9, epsrel=1e-13, limit=200)
            volume += extra * self.scale_x * self.scale_y
        return volume

    def perimeter_at(self, z: float) -> float:
        """Length of the cross-section curve at height ``z`` (mm) of the continuous surface."""
        if not 0.0 <= z < self.height_mm:
            raise ValueError(f"height {z} mm is outside the phantom (0..{self.height_mm} mm)")
        if z <= self.body_mm:
            rho = float(self.rho(np.array(z)))
        else:
            a, c, th0 = self.cap_ellipse()
            z0 = self.body_mm - c * math.sin(th0)
            rho = a * math.sqrt(max(0.0, 1.0 - ((z - z0) / c) ** 2))
        dent = self.dent
        amp = dent.depth * float(dent.b(np.array(z))) if dent is not None else 0.0
        sx, sy = self.scale_x, self.scale_y

        def speed(phi: float) -> float:
            if dent is not None and amp > 0:
                psi = (phi - dent.phi_rad) / 2.0
                k = dent.sharpness
                w = math.cos(psi) ** (2 * k)
                dw = -k * math.cos(psi) ** (2 * k - 1) * math.sin(psi)
                r, dr = rho * (1 - amp * w), -rho * amp * dw
            else:
                r, dr = rho, 0.0
            dx = sx * (dr * math.cos(phi) - r * math.sin(phi))
            dy = sy * (dr * math.sin(phi) + r * math.cos(phi))
            return math.hypot(dx, dy)

        length, _ = integrate.quad(speed, 0.0, 2 * math.pi, epsabs=1e-10, epsrel=1e-12, limit=400)
        return float(length)

    def mesh(self, n_phi: int = 256, dz_mm: float = 1.5, n_cap: int = 64) -> trimesh.Trimesh:
        """A watertight tessellation: rings of ``n_phi`` vertices, a base disc at z = 0 and
        an apex vertex."""
        zs = np.linspace(0.0, self.body_mm, max(2, math.ceil(self.body_mm / dz_mm) + 1))
        a, c, th0 = self.cap_ellipse()
        z0 = self.body_mm - c * math.sin(th0)
        ths = np.linspace(th0, math.pi / 2, n_cap + 1)[1:-1]
        ring_z = np.concatenate([zs, z0 + c * np.sin(ths)])
        ring_rho = np.concatenate([self.rho(zs), a * np.cos(ths)])
        phi = np.linspace(0.0, 2 * math.pi, n_phi, endpoint=False)
        factor = np.ones((ring_z.size, n_phi))
        if self.dent is not None:
            factor = 1.0 - self.dent.depth * self.dent.b(ring_z)[:, None] * self.dent.w(phi)[None, :]
        r = ring_rho[:, None] * factor
        x = r * np.cos(phi)[None, :] * self.scale_x
        y = r * np.sin(phi)[None, :] * self.scale_y
        z = np.broadcast_to(ring_z[:, None], x.shape)
        verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        n_rings = ring_z.size
        base_c = n_rings * n_phi
        apex = base_c + 1
        verts = np.vstack([verts, [0.0, 0.0, 0.0], [0.0, 0.0, z0 + c]])
        i = np.arange(n_rings - 1)[:, None] * n_phi
        j = np.arange(n_phi)[None, :]
        jn = (j + 1) % n_phi
        v00, v01, v10, v11 = i + j, i + jn, i + n_phi + j, i + n_phi + jn
        side = np.concatenate([np.stack([v00, v01, v11], -1).reshape(-1, 3),
                               np.stack([v00, v11, v10], -1).reshape(-1, 3)])
        jj = np.arange(n_phi)
        bottom = np.stack([np.full(n_phi, base_c), (jj + 1) % n_phi, jj], -1)
        top0 = (n_rings - 1) * n_phi
        top = np.stack([top0 + jj, top0 + (jj + 1) % n_phi, np.full(n_phi, apex)], -1)
        faces = np.concatenate([side, bottom, top])
        return trimesh.Trimesh(verts, faces, process=False)


SHAPES: dict[str, ParametricShape] = {
    "tt-conical": ParametricShape(limb="TT", r_base_mm=58.0, r_top_mm=38.0, body_mm=150.0, cap_mm=45.0,
                                  power=1.0, scale_x=1.04, scale_y=0.96),
    "tt-cylindrical": ParametricShape(limb="TT", r_base_mm=53.0, r_top_mm=49.0, body_mm=165.0,
                                      cap_mm=42.0, power=1.0, scale_x=1.0, scale_y=0.94),
    "tf-aqua": ParametricShape(limb="TF", r_base_mm=86.0, r_top_mm=60.0, body_mm=215.0, cap_mm=70.0,
                               power=1.8, scale_x=1.05, scale_y=0.95),
    "tf-ischial": ParametricShape(limb="TF", r_base_mm=84.0, r_top_mm=58.0, body_mm=225.0, cap_mm=62.0,
                                  power=1.4, scale_x=1.04, scale_y=0.96,
                                  dent=Dent(depth=0.2, z_low_mm=15.0, z_high_mm=125.0,
                                            phi_rad=math.pi, sharpness=4)),
}


@dataclass(frozen=True)
class Phantom:
    """A phantom ready to render: its watertight ground-truth surface and its facts."""

    name: str
    limb: Literal["TT", "TF"]
    mesh: trimesh.Trimesh
    analytic_volume_mm3: float | None
    parameters: dict[str, Any]
    source: str
    shape: ParametricShape | None = None

    @property
    def height_mm(self) -> float:
        return float(self.mesh.vertices[:, 2].max())

    @property
    def base_radius_mm(self) -> float:
        v = self.mesh.vertices
        low = v[v[:, 2] < 1.0]
        return float(np.hypot(low[:, 0], low[:, 1]).max())

    def volume_above(self, z_cut: float) -> float | None:
        """Analytic volume above the plane z = ``z_cut`` (None for mesh phantoms)."""
        if self.shape is None:
            return None
        return self.shape.analytic_volume() - self.shape.volume_below(z_cut)

    def perimeters(self, step_mm: float = 10.0) -> list[dict[str, float]]:
        """Analytic cross-section perimeters every ``step_mm`` along z (empty for mesh phantoms)."""
        if self.shape is None:
            return []
        zs = np.arange(step_mm, self.shape.height_mm, step_mm)
        return [{"z_mm": float(z), "perimeter_mm": self.shape.perimeter_at(float(z))} for z in zs]

    def info(self) -> dict[str, Any]:
        """Facts for ``ground_truth/phantom.json``."""
        return {
            "name": self.name,
            "limb": self.limb,
            "source": self.source,
            "parameters": self.parameters,
            "analytic_volume_mm3": self.analytic_volume_mm3,
            "mesh_volume_mm3": float(self.mesh.volume),
            "height_mm": self.height_mm,
            "base_radius_mm": self.base_radius_mm,
            "perimeters_mm": self.perimeters(),
            "units": "mm",
            "frame": "marker frame: base plane z = 0, limb along +z, distal end at the top",
        }


def _parametric(name: str) -> Phantom:
    shape = SHAPES[name]
    params = asdict(shape)
    a, c, th0 = shape.cap_ellipse()
    params["cap_ellipse"] = {"a_mm": a, "c_mm": c, "theta0_rad": th0}
    return Phantom(name=name, limb=shape.limb, mesh=shape.mesh(),
                   analytic_volume_mm3=shape.analytic_volume(), parameters=params, source="parametric",
                   shape=shape)


def _boundary_vertices(mesh: trimesh.Trimesh) -> np.ndarray:
    edges = mesh.edges_sorted
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return np.unique(uniq[counts == 1].ravel())


def load_mesh_phantom(path: Path) -> Phantom:
    """Stand a surface distal end up, cut it flat above its open proximal rim and close it
    onto the base plane z = 0 (centred on the z axis)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh phantom {path} does not exist or is not a file",
                         "give mesh:PATH with an existing STL/PLY/OBJ surface in millimetres")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(f"cannot read mesh phantom {path}: {' '.join(str(exc).split())[:120]}",
                         "give an STL/PLY/OBJ surface file") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) < 4:
        raise InputError(f"{path} holds no triangle surface", "give an STL/PLY/OBJ surface file")
    mesh = loaded
    mesh.merge_vertices()
    extent = float(np.max(mesh.extents))
    if extent < 30.0 or extent > 2000.0:
        raise InputError(f"{path}: the surface is {extent:.3g} units long; expected millimetres (30-2000)",
                         "scale the mesh to millimetres")
    verts = mesh.vertices - mesh.vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(verts, full_matrices=False)
    axis = vt[0]
    boundary = _boundary_vertices(mesh)
    if boundary.size:
        rim = mesh.vertices[boundary].mean(axis=0)
        if np.dot(rim - mesh.vertices.mean(axis=0), axis) > 0:
            axis = -axis
    else:
        proj = verts @ axis
        lo, hi = proj < np.quantile(proj, 0.1), proj > np.quantile(proj, 0.9)
        if np.ptp(verts[lo], axis=0).sum() < np.ptp(verts[hi], axis=0).sum():
            axis = -axis
    # rotation taking ``axis`` (proximal -> distal) onto +z
    rot = trimesh.geometry.align_vectors(axis, [0.0, 0.0, 1.0])
    mesh = mesh.copy()
    mesh.apply_transform(rot)
    z = mesh.vertices[:, 2]
    if boundary.size:
        z_cut = float(z[boundary].max()) + 2.0
    else:
        z_cut = float(z.min()) + 0.05 * float(np.ptp(z))
    try:
        cut = trimesh.intersections.slice_mesh_plane(mesh, plane_normal=[0.0, 0.0, 1.0],
                                                     plane_origin=[0.0, 0.0, z_cut], cap=True)
    except Exception as exc:
        raise InputError(f"{path}: cannot close the surface at its proximal cut ({exc})",
                         "give a surface that is open only at its proximal end") from exc
    cut.merge_vertices()
    trimesh.repair.fix_normals(cut)
    if not cut.is_watertight or cut.volume <= 0:
        raise InputError(f"{path}: the surface is not closed after cutting it at its proximal end",
                         "close small holes in the mesh (e.g. with MeshLab) and retry")
    section = cut.vertices[np.abs(cut.vertices[:, 2] - z_cut) < 1e-6]
    centre = section[:, :2].mean(axis=0) if len(section) else cut.vertices[:, :2].mean(axis=0)
    cut.apply_translation([-centre[0], -centre[1], -z_cut])
    height = float(cut.vertices[:, 2].max())
    low = cut.vertices[cut.vertices[:, 2] < 1.0]
    base_radius = float(np.hypot(low[:, 0], low[:, 1]).max())
    if base_radius > MAX_BASE_RADIUS_MM:
        raise InputError(f"{path}: the closed base is {2 * base_radius:.0f} mm wide, more than "
                         f"the {2 * MAX_BASE_RADIUS_MM:.0f} mm inside the marker ring",
                         "give a narrower limb surface")
    # transfemoral limbs are longer and wider than transtibial ones
    limb: Literal["TT", "TF"] = "TF" if height > 270 or 2 * base_radius > 150 else "TT"
    return Phantom(name=f"mesh:{path.name}", limb=limb, mesh=cut, analytic_volume_mm3=None,
                   parameters={"path": str(path), "cut_above_rim_mm": 2.0}, source=str(path))


def get_phantom(name: str) -> Phantom:
    """A phantom by name: one of :data:`PARAMETRIC` or ``mesh:PATH``."""
    if name.startswith("mesh:"):
        if not name[5:].strip():
            raise InputError("'mesh:' needs a path", "give mesh:PATH with an STL/PLY/OBJ surface in mm")
        return load_mesh_phantom(Path(name[5:]).expanduser())
    if name not in SHAPES:
        raise InputError(f"unknown phantom '{name}'",
                         f"use one of {', '.join(PARAMETRIC)} or mesh:PATH")
    return _parametric(name)


def phantom_info(name: str) -> dict[str, Any]:
    """Facts about a phantom (name, limb, parameters, ``analytic_volume_mm3``, ``height_mm``...),
    the same as ``ground_truth/phantom.json``."""
    return get_phantom(name).info()
