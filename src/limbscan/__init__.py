"""limbscan: automated photogrammetry of residual limbs.

Smartphone video or photos of a limb standing on an ArUco marker base become a
metrically scaled, smoothed mesh with the clinical measurements a prosthetist
needs (ROI volume, axial perimeters), and meshes can be validated against a
reference with the clinical accuracy metrics.
"""

from __future__ import annotations

import os

# On small shared machines OpenMP busy-waiting (PyMeshLab, COLMAP, Open3D) costs
# far more than it gains; passive waiting is set before any of them is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
