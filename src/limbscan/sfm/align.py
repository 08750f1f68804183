"""The Sim3 from the SfM frame to the marker frame over the camera centres (stage D)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from limbscan.records import MarkerPose


@dataclass
class Alignment:
    """Sim3 from the SfM frame to the marker frame and its camera-centre residuals (mm)."""

    sim3: pycolmap.Sim3d | None
    residuals_mm: dict[str, float] = field(default_factory=dict)
    method: str = ""

    @property
    def median_mm(self) -> float:
        return float(np.median(list(self.residuals_mm.values()))) if self.residuals_mm else np.inf

    @property
    def max_mm(self) -> float:
        return float(np.max(list(self.residuals_mm.values()))) if self.residuals_mm else np.inf

    @property
    def scale(self) -> float:
        return float(self.sim3.scale) if self.sim3 is not None else float("nan")

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "method": self.method,
            "common_images": len(self.residuals_mm),
            "residual_median_mm": round(self.median_mm, 4) if self.residuals_mm else None,
            "residual_max_mm": round(self.max_mm, 4) if self.residuals_mm else None,
            "scale": self.scale,
        }
        if self.sim3 is not None:
            out["matrix"] = np.asarray(self.sim3.matrix()).tolist()
        return out


def camera_centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {img.name: np.asarray(img.projection_center()) for img in rec.images.values()
            if img.has_pose}


def centre_residuals(rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose]
                     ) -> dict[str, float]:
    return {name: float(np.linalg.norm(c - poses[name].centre))
            for name, c in camera_centres(rec).items() if name in poses}


def align_to_markers(rec: pycolmap.Reconstruction, poses: dict[str, MarkerPose],
                     ransac_max_error_mm: float, min_common: int = 3) -> Alignment:
    """Estimate the SfM -> marker-frame Sim3 from camera centres and apply it to ``rec``.

    RANSAC (``align_reconstruction_to_locations``, inlier threshold in mm) first;
    if it finds no model, a least-squares Sim3 over all common centres, so the
    residual can still be reported. ``rec`` is transformed in place only when a
    Sim3 was found."""
    centres = camera_centres(rec)
    names = [n for n in centres if n in poses]
    if len(names) < min_common:
        return Alignment(None, {}, "none")
    tgt = np.array([poses[n].centre for n in names])
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = ransac_max_error_mm
    ransac.min_inlier_ratio = 0.3
    ransac.random_seed = 0
    sim3 = pycolmap.align_reconstruction_to_locations(rec, names, tgt, min_common, ransac)
    method = "ransac"
    if sim3 is None:
        src = np.array([centres[n] for n in names])
        sim3 = pycolmap.estimate_sim3d(src, tgt)
        method = "least-squares"
    if sim3 is None:
        return Alignment(None, {}, "failed")
    rec.transform(sim3)
    return Alignment(sim3, centre_residuals(rec, poses), method)
