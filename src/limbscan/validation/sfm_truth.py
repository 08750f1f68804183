"""Accuracy of a stage D sparse model against a synthetic scan's ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from limbscan.fileio import read_json
from limbscan.sfm.align import camera_centres


def load_truth_centres(path: Path) -> dict[str, np.ndarray]:
    """Camera centres of a synthetic scan's ``ground_truth/cameras.json``, keyed by frame name."""
    from limbscan.scanfolder import frame_name

    data = read_json(path)
    out = {}
    for entry in data["frames"]:
        R = np.asarray(entry["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(entry["t"], dtype=np.float64).reshape(3)
        out[frame_name(int(entry["index"]))] = -R.T @ t
    return out


def ground_truth_errors(rec: pycolmap.Reconstruction, truth_centres: dict[str, np.ndarray],
                        limb_mesh: Path | None = None, min_height_mm: float = 3.0,
                        max_surface_mm: float = 10.0) -> dict[str, Any]:
    """Accuracy of an aligned model against a synthetic scan's ground truth.

    Camera centres: distance to the true centres (mm). Scale error: ``|s - 1|`` of the
    least-squares Sim3 from the model's centres to the true ones. Points: unsigned
    distance to the true limb surface of the points above ``min_height_mm`` (off the
    base) and within ``max_surface_mm`` of it (so stray base points do not count)."""
    centres = camera_centres(rec)
    names = sorted(n for n in centres if n in truth_centres)
    out: dict[str, Any] = {"frames_compared": len(names)}
    if len(names) >= 3:
        src = np.array([centres[n] for n in names])
        tgt = np.array([truth_centres[n] for n in names])
        err = np.linalg.norm(src - tgt, axis=1)
        sim3 = pycolmap.estimate_sim3d(src, tgt)
        out.update(centre_error_median_mm=float(np.median(err)),
                   centre_error_max_mm=float(err.max()),
                   scale_error_pct=(abs(float(sim3.scale) - 1.0) * 100.0
                                    if sim3 is not None else None))
    if limb_mesh is not None and rec.num_points3D():
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(limb_mesh)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        xyz = np.array([p.xyz for p in rec.points3D.values()])
        xyz = xyz[xyz[:, 2] > min_height_mm]
        if len(xyz):
            d = scene.compute_distance(o3d.core.Tensor.from_numpy(xyz.astype(np.float32))).numpy()
            near = d[d < max_surface_mm]
            out.update(limb_points=len(near),
                       limb_point_distance_median_mm=(float(np.median(near)) if len(near)
                                                      else None),
                       limb_point_distance_p90_mm=(float(np.percentile(near, 90)) if len(near)
                                                   else None))
    return out
