"""Silhouette hull and truncated signed-distance fusion into one watertight surface.

The volume is a narrow band of voxels around the silhouette hull (visual hull of
the object masks). Every band voxel gets

* a silhouette distance: the largest signed distance (mm, positive outside) to
  the mask outlines over the carving views, from 2-D distance transforms;
* a truncated signed distance averaged over the depth maps that see it.

The surface is the zero level of ``max(depth TSDF, silhouette distance, box)``:
depth maps give the shape where they see it, the silhouettes carve away what no
depth map removed and fill what no depth map saw (so the result is closed), and
the box cuts the base slab below ``z_min``. Marching cubes runs in Open3D's
``t.geometry.VoxelBlockGrid`` (its TSDF buffer is filled from the band).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh
from numpy.typing import NDArray

from limbscan.dense.filter import pixel_index, sample_depth
from limbscan.dense.stereo import DepthMap
from limbscan.dense.views import F32, FloatArray, View
from limbscan.logs import progress

log = logging.getLogger(__name__)

BLOCK = 8  # voxels per block side (Open3D block resolution)


@dataclass
class Silhouettes:
    """Per-view signed pixel distance to the mask outline (positive outside).

    With ``upper`` set, points above ``z_split`` use the ``upper`` distances (the limb
    silhouettes) and the others the object masks' (limb + base).
    """

    views: list[View]
    sdf_px: list[NDArray[np.float32]]
    margin_px: float
    upper: list[NDArray[np.float32]] | None = None
    z_split: float = 0.0
    votes: int = 1
    """A point is carved when at least this many views put it outside their mask (the
    ``votes``-th largest distance is used): one wrong mask cannot carve the limb."""

    @staticmethod
    def signed_distance(mask: NDArray[np.bool_]) -> NDArray[np.float32]:
        m = mask.astype(np.uint8)
        outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
        inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
        return np.asarray(outside - inside, dtype=np.float32)

    @classmethod
    def from_views(cls, views: list[View], margin_px: float, votes: int = 1) -> Silhouettes:
        return cls(views, [cls.signed_distance(v.mask) for v in views], margin_px, votes=votes)

    def with_upper(self, masks: list[NDArray[np.bool_]], z_split: float) -> Silhouettes:
        return Silhouettes(self.views, self.sdf_px, self.margin_px,
                           [self.signed_distance(m) for m in masks], z_split, self.votes)

    def distance(self, pts: F32, min_views: int = 3, cutoff: float = np.inf) -> NDArray[np.float32]:
        """Silhouette signed distance (mm) of world points (3 x N); +inf where too few views see them.

        Points whose distance already exceeds ``cutoff`` are dropped from the later
        views (their value is then only a lower bound above ``cutoff``).
        """
        n = pts.shape[1]
        # the `votes` largest distances so far, largest first (best = the votes-th)
        top = np.full((max(1, self.votes), n), -np.inf, np.float32)
        best = top[-1]
        seen = np.zeros(n, np.int32)
        active = np.arange(n)
        sub = pts
        for k, (v, sdf) in enumerate(zip(self.views, self.sdf_px, strict=True)):
            if k and k % 4 == 0 and np.isfinite(cutoff):
                keep = best[active] <= cutoff
                if not keep.all():
                    active = active[keep]
                    sub = np.ascontiguousarray(pts[:, active])
            w, h = v.size
            u, vv, z = v.project(sub)
            flat, ok = pixel_index(u, vv, w, h)
            ok &= z > 1e-3
            d_px = sdf.reshape(-1)[flat]
            if self.upper is not None:
                d_px = np.where(sub[2] > self.z_split, self.upper[k].reshape(-1)[flat], d_px)
            d_mm = (d_px - np.float32(self.margin_px)) * (z * np.float32(1.0 / v.K[0, 0]))
            new = np.where(ok, d_mm, -np.inf).astype(np.float32)
            for j in range(top.shape[0]):  # insert into the sorted top list
                cur = top[j, active]
                top[j, active] = np.maximum(cur, new)
                new = np.minimum(cur, new)
            seen[active] += ok
        best = top[-1].copy()
        far = best > cutoff
        best[(seen < min_views) & ~far] = np.inf
        return best


@dataclass(frozen=True)
class Box:
    lo: FloatArray
    hi: FloatArray

    def distance(self, pts: F32) -> NDArray[np.float32]:
        """Signed distance (mm) to the box of points (3 x N), positive outside (Chebyshev-style)."""
        lo = self.lo.astype(np.float32)[:, None]
        hi = self.hi.astype(np.float32)[:, None]
        d = np.maximum(lo - pts, pts - hi)
        return np.asarray(d.max(axis=0), dtype=np.float32)


def grid_points(lo: FloatArray, hi: FloatArray, step: float) -> F32:
    """Grid points (3 x N float32) from ``lo`` to ``hi``."""
    axes = [np.arange(lo[i], hi[i] + step * 0.5, step, dtype=np.float32) for i in range(3)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g])


def hull_points(sil: Silhouettes, search: Box, step: float) -> F32:
    """Grid points (3 x N, spacing ``step``) inside the silhouette hull."""
    pts = grid_points(search.lo, search.hi, step)
    inside = sil.distance(pts, cutoff=step) <= 0
    return np.ascontiguousarray(pts[:, inside])


def bounding_box(pts: F32, pad: float, z_lo: float) -> Box:
    lo = np.array([pts[0].min() - pad, pts[1].min() - pad, z_lo], dtype=np.float64)
    hi = np.array([pts[0].max() + pad, pts[1].max() + pad, pts[2].max() + pad], dtype=np.float64)
    return Box(lo, hi)


@dataclass
class Band:
    """Allocated blocks of the fusion volume and their voxels."""

    voxel: float
    blocks: NDArray[np.int32]
    """B x 3 integer block coordinates."""
    points: F32
    """3 x (B*512) voxel centres, block-major, local order z, y, x as Open3D stores them."""
    active: NDArray[np.bool_]
    """Voxels of the band proper (the others lie deep inside the hull)."""


def make_band(sil: Silhouettes, box: Box, voxel: float, band_in_mm: float) -> Band:
    """Blocks whose centre lies within the band ``[-band_in, block radius]`` of the clipped hull."""
    bsize = BLOCK * voxel
    blo = np.floor(box.lo / bsize).astype(np.int32) - 1
    bhi = np.ceil(box.hi / bsize).astype(np.int32) + 1
    axes = [np.arange(blo[i], bhi[i] + 1) for i in range(3)]
    bc = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.int32)
    centres = np.ascontiguousarray(((bc.astype(np.float64) + 0.5) * bsize - 0.5 * voxel).T.astype(np.float32))
    radius = 0.5 * np.sqrt(3.0) * bsize + voxel
    d = np.maximum(sil.distance(centres, cutoff=2 * radius), box.distance(centres))
    near = (d <= radius) & (d >= -band_in_mm - radius)
    if sil.upper is not None:
        # Below the split the silhouettes include the base: keep the whole slab.
        near |= (d <= radius) & (centres[2] <= sil.z_split + radius)
    # Blocks deep inside are allocated too (marching cubes needs closed neighbourhoods),
    # but they are simply "inside": nothing is computed for them.
    sel = d <= radius
    blocks = bc[sel]
    active = np.repeat(near[sel], BLOCK ** 3)
    # Local voxel order inside a block: Open3D stores [z][y][x].
    lz, ly, lx = np.meshgrid(np.arange(BLOCK), np.arange(BLOCK), np.arange(BLOCK), indexing="ij")
    local = np.stack([lx.ravel(), ly.ravel(), lz.ravel()], axis=1)
    idx = (blocks[:, None, :] * BLOCK + local[None, :, :]).reshape(-1, 3)
    return Band(voxel, blocks, np.ascontiguousarray((idx.astype(np.float32) * np.float32(voxel)).T), active)


def integrate(points: F32, depths: list[DepthMap], trunc_mm: float, free_weight: float = 1.0,
              cos_power: float = 0.0) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Mean truncated signed distance (mm) of voxels (3 x N) over the depth maps, and weights.

    With ``cos_power`` > 0 each depth weighs ``cos ** cos_power`` (its ray-normal angle,
    :attr:`DepthMap.cos`): depths seen at grazing angles are the noisiest.
    """
    n = points.shape[1]
    acc = np.zeros(n, np.float32)
    wsum = np.zeros(n, np.float32)
    tr = np.float32(trunc_mm)
    fw = np.float32(free_weight)
    for dm in progress(depths, "fusing depth maps"):
        u, v, z = dm.project(points)
        d, _inside = sample_depth(dm, u, v)
        sdf = d - z
        ok = (d > 0) & (sdf > -tr)
        # Free space far in front of a depth weighs less than a nearby surface: a voxel just
        # inside the limb whose projection falls on the base beside it must not be carved.
        wgt = np.where(ok, np.where(sdf > tr, fw, np.float32(1.0)), np.float32(0.0))
        if cos_power > 0 and dm.cos is not None:
            flat, inside = pixel_index(u, v, *dm.size)
            c = np.where(inside, dm.cos.reshape(-1)[flat], np.float32(0.0))
            wgt = wgt * np.power(np.maximum(c, np.float32(0.05)), np.float32(cos_power))
        acc += wgt * np.minimum(sdf, tr)
        wsum += wgt
    mean = np.zeros(n, np.float32)
    np.divide(acc, wsum, out=mean, where=wsum > 0)
    return mean, wsum


def spread(points: F32, voxel: float, tsdf: NDArray[np.float32], weight: NDArray[np.float32],
           radius: int, fill_only: bool, sigma: float = 0.0
           ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Weighted filter of the fused distances on the voxel grid: a box of ``2 * radius + 1``
    voxels, or a Gaussian of ``sigma`` voxels cut at ``radius``.

    With ``fill_only`` only voxels that no depth map observed take the weighted mean of
    their observed neighbours (free space above the base that every depth map missed
    would otherwise stay "inside" the loose object hull); otherwise every voxel is smoothed.
    """
    from scipy import ndimage

    if radius <= 0 or points.shape[1] == 0:
        return tsdf, weight
    ijk = np.rint(points / np.float32(voxel)).astype(np.int64)
    lo = ijk.min(axis=1, keepdims=True)
    ijk -= lo
    dims = tuple(int(d) + 1 for d in ijk.max(axis=1))
    flat = np.ravel_multi_index((ijk[0], ijk[1], ijk[2]), dims)
    size = 2 * radius + 1

    def filt(a: NDArray[np.float32]) -> NDArray[np.float32]:
        if sigma > 0:
            return np.asarray(ndimage.gaussian_filter(a, sigma, mode="constant", truncate=radius / sigma))
        return np.asarray(ndimage.uniform_filter(a, size=size, mode="constant"))

    acc = np.zeros(int(np.prod(dims)), np.float32)
    acc[flat] = tsdf * weight
    acc = filt(acc.reshape(dims)).reshape(-1)[flat]
    wsum = np.zeros(int(np.prod(dims)), np.float32)
    wsum[flat] = weight
    wsum = filt(wsum.reshape(dims)).reshape(-1)[flat]
    mean = np.zeros_like(tsdf)
    np.divide(acc, wsum, out=mean, where=wsum > 1e-6)
    if fill_only:
        miss = (weight <= 0) & (wsum > 1e-6)
        out_t, out_w = tsdf.copy(), weight.copy()
        out_t[miss] = mean[miss]
        out_w[miss] = wsum[miss]
        return out_t, out_w
    ok = wsum > 1e-6
    out_w = np.where(ok, wsum * size ** 3, weight).astype(np.float32)
    return np.where(ok, mean, tsdf).astype(np.float32), out_w


def extract_mesh(band: Band, sdf_mm: NDArray[np.float32]) -> trimesh.Trimesh:
    """Marching cubes of the band's signed distances through Open3D's VoxelBlockGrid."""
    nb = len(band.blocks)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),  # type: ignore[arg-type]
        voxel_size=float(band.voxel), block_resolution=BLOCK,
        block_count=max(nb + 16, 64), device=o3c.Device("CPU:0"))
    hm = vbg.hashmap()
    keys = o3c.Tensor.from_numpy(np.ascontiguousarray(band.blocks, dtype=np.int32))
    hm.activate(keys)
    buf, found = hm.find(keys)
    if not bool(found.numpy().all()):
        raise RuntimeError("voxel block allocation failed")
    order = buf.numpy().astype(np.int64)
    tsdf = vbg.attribute("tsdf")
    weight = vbg.attribute("weight")
    cap = int(tsdf.shape[0])
    t_arr = np.ones((cap, BLOCK, BLOCK, BLOCK, 1), np.float32)
    w_arr = np.zeros((cap, BLOCK, BLOCK, BLOCK, 1), np.float32)
    vals = np.clip(sdf_mm / (4.0 * band.voxel), -1.0, 1.0).reshape(nb, BLOCK, BLOCK, BLOCK, 1)
    t_arr[order] = vals
    w_arr[order] = 1.0
    tsdf[:] = o3c.Tensor.from_numpy(t_arr)
    weight[:] = o3c.Tensor.from_numpy(w_arr)
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5)
    v = mesh.vertex.positions.numpy().astype(np.float64)
    f = mesh.triangle.indices.numpy().astype(np.int64)
    tm = trimesh.Trimesh(v, f, process=True)
    tm.update_faces(tm.nondegenerate_faces())
    tm.update_faces(tm.unique_faces())
    tm.remove_unreferenced_vertices()
    return tm


def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected piece with the most faces (scipy graph components, no networkx)."""
    if len(mesh.faces) == 0:
        return mesh
    comps = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)),
                                               min_len=1, engine="scipy")
    if len(comps) <= 1:
        return mesh
    best = max(comps, key=len)
    out = trimesh.Trimesh(mesh.vertices, mesh.faces[np.sort(best)], process=False)
    out.remove_unreferenced_vertices()
    return out
