"""Stage B's masks exposed under COLMAP's and OpenMVS's names (hard links, or copies)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from limbscan.errors import InputError


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _export(src_dir: Path, dst_dir: Path, name: str) -> list[Path]:
    src_dir, dst_dir = Path(src_dir), Path(dst_dir)
    masks = sorted(src_dir.glob("*.png"))
    if not masks:
        raise InputError(f"no masks in {src_dir}", "run the masks stage first")
    dst_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for m in masks:
        target = dst_dir / name.format(name=m.name, stem=m.stem)
        _link_or_copy(m, target)
        out.append(target)
    return out


def export_masks_colmap(src_dir: Path, dst_dir: Path) -> list[Path]:
    """Expose masks under COLMAP's names: ``<image name>.png`` (e.g. ``frame_000123.png.png``).

    Hard links (copies where links are impossible) into ``dst_dir``; black = ignored."""
    return _export(src_dir, dst_dir, "{name}.png")


def export_masks_openmvs(src_dir: Path, dst_dir: Path) -> list[Path]:
    """Expose masks under OpenMVS's names: ``<image stem>.mask.png`` (label 0 = ignored)."""
    return _export(src_dir, dst_dir, "{stem}.mask.png")
