"""COLMAP's (glog) messages in the stage's tool log instead of on the console."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pycolmap

from limbscan.tools import native_stderr_to


@contextlib.contextmanager
def colmap_log(path: Path) -> Iterator[None]:
    """Send COLMAP's (glog) messages to ``path`` instead of the console.

    glog appends a time stamp to the file name it is given; the files it wrote are
    gathered into ``path`` at the end. What COLMAP prints to stderr past glog's settings
    (the bundle adjustments' headings and reports) goes to ``path`` as well."""
    path.parent.mkdir(parents=True, exist_ok=True)
    before = set(path.parent.glob(path.name + "*"))
    old_also: Any = pycolmap.logging.alsologtostderr
    old_threshold: Any = pycolmap.logging.stderrthreshold
    try:
        pycolmap.logging.alsologtostderr = False
        pycolmap.logging.stderrthreshold = int(pycolmap.logging.FATAL)
        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(path))
        with native_stderr_to(path):
            yield
    finally:
        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, "")
        pycolmap.logging.alsologtostderr = old_also
        pycolmap.logging.stderrthreshold = old_threshold
        written = sorted(set(path.parent.glob(path.name + "?*")) - before)
        if written:
            with open(path, "a", encoding="utf-8") as dst:
                for part in written:
                    with contextlib.suppress(OSError):
                        dst.write(part.read_text(encoding="utf-8", errors="replace"))
                        part.unlink()
