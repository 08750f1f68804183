"""One error hierarchy for the whole project.

Every failure a user can cause or fix is a :class:`LimbscanError`; the CLI prints
its one-line message (with the hint) and exits non-zero. Anything else is a bug
and shows a traceback.
"""

from __future__ import annotations

import errno
from pathlib import Path
from typing import ClassVar

MAX_MESSAGE = 600
MAX_HINT = 300


def _bounded(text: str, limit: int) -> str:
    flat = " ".join(str(text)[: 4 * limit].split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


class LimbscanError(Exception):
    """Base class: a failure with a one-line message and an optional hint."""

    exit_code = 2

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def one_line(self) -> str:
        """The message and the hint on one line, each cut to a bounded length (a hostile
        input must not make the error itself huge)."""
        text = _bounded(self.message, MAX_MESSAGE)
        if self.hint:
            text += f" -- fix: {_bounded(self.hint, MAX_HINT)}"
        return text

    def __str__(self) -> str:
        return self.one_line()


class InputError(LimbscanError):
    """The user's input (folder, file, argument) is missing or invalid."""


class ConfigError(InputError):
    """A configuration file or value is invalid (names the key and the file)."""


class FileSystemError(LimbscanError):
    """A file or folder could not be read or written (permissions, read-only or full disk,
    a file where a folder should be)."""

    exit_code = 7

    HINTS: ClassVar[dict[int, str]] = {
        errno.EACCES: "check the permissions of that path, or choose another --work folder",
        errno.EPERM: "check the permissions of that path, or choose another --work folder",
        errno.EROFS: "the file system is read-only: choose a --work folder on a writable disk",
        errno.ENOSPC: "the disk is full: free some space or choose a --work folder on "
                      "another disk, then rerun (finished stages are kept)",
        errno.EDQUOT: "the disk quota is exceeded: free some space, then rerun",
        errno.ENOTDIR: "a file stands where a folder is needed: give a folder path",
        errno.EEXIST: "a file stands where a folder is needed: give a folder path",
        errno.EISDIR: "a folder stands where a file is needed: give a file path",
        errno.ENOENT: "the folder does not exist: create it first or fix the path",
    }

    @classmethod
    def from_os_error(cls, exc: OSError) -> FileSystemError:
        where = exc.filename if exc.filename is not None else "a file"
        reason = exc.strerror or type(exc).__name__
        return cls(f"cannot use {where}: {reason}",
                   cls.HINTS.get(exc.errno or 0, "check the path and the disk"))


class MissingToolError(LimbscanError):
    """An external program or optional package is not installed."""

    exit_code = 3


class ToolError(LimbscanError):
    """An external program ran and failed."""

    exit_code = 4

    def __init__(
        self,
        tool: str,
        returncode: int,
        log_path: Path | None,
        last_lines: list[str] | None = None,
        hint: str | None = None,
    ) -> None:
        tail = " | ".join(line.strip() for line in (last_lines or [])[-3:] if line.strip())
        where = f", log {log_path}" if log_path else ""
        msg = f"{tool} failed with exit code {returncode}{where}"
        if tail:
            msg += f": {tail}"
        super().__init__(msg, hint)
        self.tool = tool
        self.returncode = returncode
        self.log_path = log_path
        self.last_lines = last_lines or []


class StageError(LimbscanError):
    """A pipeline stage could not produce a trustworthy result."""

    exit_code = 5

    def __init__(self, stage: str, message: str, hint: str | None = None) -> None:
        super().__init__(f"stage '{stage}': {message}", hint)
        self.stage = stage


class NotImplementedStageError(StageError):
    """A stage whose implementation has not landed yet."""

    def __init__(self, stage: str) -> None:
        super().__init__(
            stage,
            "not implemented yet",
            f"run with --to the stage before '{stage}' until it lands",
        )
