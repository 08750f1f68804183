"""Loading and sanity checks of meshes given to the validation commands."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.meshio import load_mesh as read_mesh

log = logging.getLogger(__name__)

_KNOWN_FACTORS = (10.0, 25.4, 1000.0)
"""Unit factors a mesh is commonly off by: cm, inch and metre against mm."""


def load_mesh(path: Path, role: str = "mesh", scale: float = 1.0) -> trimesh.Trimesh:
    """Read a triangle mesh in millimetres with :func:`limbscan.meshio.load_mesh`
    (merged, cleaned, consistently wound, outward normals when closed).

    ``role`` names the mesh in error messages ("TEST", "REF"); ``scale``
    multiplies the coordinates (e.g. 1000 for a mesh in metres). Raises a one-line
    :class:`InputError` for a missing, unreadable or empty file."""
    try:
        mesh = read_mesh(Path(path))
    except InputError as exc:
        raise InputError(f"{role}: {exc.message}", exc.hint) from exc
    if len(mesh.faces) == 0 or len(mesh.vertices) < 3:
        raise InputError(
            f"{role}: mesh {path} is empty (only degenerate triangles)",
            "check the export; a point cloud must be meshed first",
        )
    if not np.isfinite(mesh.vertices).all():
        raise InputError(
            f"{role}: mesh {path} has NaN or infinite vertex coordinates", "repair or export the mesh again"
        )
    if scale != 1.0:
        if not (scale > 0 and np.isfinite(scale)):
            raise InputError(f"{role} scale must be a positive number, got {scale}")
        mesh.apply_scale(scale)
    return mesh


def diagonal(mesh: trimesh.Trimesh) -> float:
    """Bounding-box diagonal length."""
    lo, hi = mesh.bounds
    return float(np.linalg.norm(hi - lo))


def check_units(
    test: trimesh.Trimesh,
    ref: trimesh.Trimesh,
    test_name: str,
    ref_name: str,
    options: tuple[str, str] | None = ("--test-scale", "--ref-scale"),
) -> None:
    """Raise a one-line :class:`InputError` when the two meshes are obviously in
    different units (bounding-box diagonals differ by a factor of 8 or more), with the
    scale factor that would fix it; also when the reference is too small to be a limb
    in millimetres."""
    d_test, d_ref = diagonal(test), diagonal(ref)
    if d_test <= 0 or d_ref <= 0:
        raise InputError(f"{test_name if d_test <= 0 else ref_name} is degenerate (all vertices coincide)")
    ratio = d_ref / d_test
    if ratio >= 8 or ratio <= 1 / 8:
        big = max(ratio, 1 / ratio)
        factor = min(_KNOWN_FACTORS, key=lambda f: abs(np.log(big / f)))
        which = test_name if ratio > 1 else ref_name
        guess = {10.0: "centimetres", 25.4: "inches", 1000.0: "metres"}[factor]
        raise InputError(
            f"units mismatch suspected: bounding-box diagonal of {test_name} is {d_test:.4g} and of "
            f"{ref_name} {d_ref:.4g} (ratio {ratio:.4g}); {which} looks like {guess}",
            f"rescale it, e.g. {options[0] if ratio > 1 else options[1]} {factor:g}"
            if options
            else f"rescale {which} by {factor:g} to millimetres (every mesh must be in mm)",
        )
    if d_ref < 20:
        raise InputError(
            f"{ref_name} is only {d_ref:.4g} units across: both meshes look like metres, not millimetres",
            f"rescale both, e.g. {options[0]} 1000 {options[1]} 1000"
            if options
            else "rescale them, e.g. --scale 1000",
        )
