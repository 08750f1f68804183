"""Logging set-up (handlers are set only here, by the CLI) and progress bars."""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

_FILE_HANDLER: logging.Handler | None = None


def setup_console(debug: bool = False) -> None:
    root = logging.getLogger("limbscan")
    root.setLevel(logging.DEBUG)
    for h in list(root.handlers):
        if getattr(h, "_limbscan_console", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.DEBUG if debug else logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(message)s", "%H:%M:%S"))
    handler._limbscan_console = True  # type: ignore[attr-defined]
    root.addHandler(handler)


def add_file_log(path: Path) -> None:
    """Log everything (DEBUG) to ``path`` as well (one file handler at a time)."""
    global _FILE_HANDLER
    root = logging.getLogger("limbscan")
    if _FILE_HANDLER is not None:
        root.removeHandler(_FILE_HANDLER)
        _FILE_HANDLER.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root.addHandler(handler)
    _FILE_HANDLER = handler


def remove_file_log() -> None:
    global _FILE_HANDLER
    if _FILE_HANDLER is not None:
        logging.getLogger("limbscan").removeHandler(_FILE_HANDLER)
        _FILE_HANDLER.close()
        _FILE_HANDLER = None


def progress(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """A progress bar on a terminal; periodic log lines otherwise."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if sys.stderr.isatty():
        from rich.progress import track

        yield from track(items, description=description, total=total, transient=True)
        return
    logger = logging.getLogger("limbscan.progress")
    step = max(1, (total or 0) // 10) if total else 50
    n = 0
    for n, item in enumerate(items, 1):
        yield item
        if n % step == 0:
            logger.debug("%s: %d/%s", description, n, total if total else "?")
    logger.debug("%s: %d done", description, n)
