"""Mesh files: read (checked, merged, cleaned) and written atomically, format by suffix.

Every mesh the pipeline reads or writes (the dense and smoothed meshes of a work folder,
the published results, the meshes ``limbscan measure`` and ``compare`` are given) goes
through here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from limbscan.errors import InputError
from limbscan.fileio import atomic_path

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off", ".glb", ".gltf")


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Read a triangle mesh (STL/PLY/OBJ...), merged and cleaned of degenerate faces.

    Raises a one-line :class:`InputError` for a missing, unreadable or empty file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file {path} does not exist",
                         "give the path of an STL, PLY or OBJ mesh in millimetres")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: unsupported mesh format '{path.suffix}'",
                         f"convert it to one of {', '.join(s[1:] for s in MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on broken files
        raise InputError(f"could not read mesh {path}: {type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]}",
                         "check that the file is a complete STL/PLY/OBJ mesh") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(f"mesh {path} holds no triangles",
                         "give a triangle mesh (a point cloud cannot be measured)")
    return clean_mesh(loaded)


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop faces with repeated vertices and duplicate faces,
    and make the winding consistent where it is not."""
    mesh = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                           faces=np.asarray(mesh.faces, dtype=np.int64), process=True)
    f = mesh.faces
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    mesh.update_faces(ok)
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh



def write_mesh(mesh: trimesh.Trimesh, path: Path) -> None:
    """Write a mesh atomically, its format from the suffix."""
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=Path(path).suffix.lstrip(".").lower())
