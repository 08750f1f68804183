"""One run at a time per work folder: an advisory lock held for the whole run.

The lock is ``fcntl.flock`` on ``<work>/.limbscan.lock``: the kernel releases it when
the holding process ends, however it ends (a crash or ``kill -9`` leaves no stale lock
to clean up). The file records who holds it (pid, host, start time, command line) so
that a second run can say whom it is waiting for.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from types import TracebackType

from limbscan.errors import LimbscanError

LOCK_NAME = ".limbscan.lock"

_HELD: dict[Path, int] = {}
"""Locks this process holds (path -> nesting depth): ``run_scan`` and the runner both lock."""


class WorkFolderBusyError(LimbscanError):
    """Another run holds the work folder."""

    exit_code = 6


class WorkFolderLock:
    """``with WorkFolderLock(work_dir): ...`` -- raises :class:`WorkFolderBusyError` at once
    when another process holds it (re-entrant within one process)."""

    def __init__(self, work_dir: Path) -> None:
        self.path = (Path(work_dir) / LOCK_NAME).resolve()
        self._fd: int | None = None

    def __enter__(self) -> WorkFolderLock:
        if self.path in _HELD:
            _HELD[self.path] += 1
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe(fd)
            os.close(fd)
            raise WorkFolderBusyError(
                f"work folder {self.path.parent} is in use by another limbscan run ({holder})",
                "wait for that run to finish, or give this one another --work folder") from None
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                 "command": " ".join(sys.argv)[:300]}).encode())
        self._fd = fd
        _HELD[self.path] = 1
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        _HELD[self.path] -= 1
        if _HELD[self.path] > 0:
            return
        del _HELD[self.path]
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _describe(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "holder unknown"
    return f"pid {info.get('pid')} on {info.get('host', '?')} since {info.get('started', '?')}"
