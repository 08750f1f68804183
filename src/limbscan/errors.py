"""One error hierarchy for the whole project.

Every failure a user can cause or fix is a :class:`LimbscanError`; the CLI prints
its one-line message (with the hint) and exits non-zero. Anything else is a bug
and shows a traceback.
"""

from __future__ import annotations

from pathlib import Path


class LimbscanError(Exception):
    """Base class: a failure with a one-line message and an optional hint."""

    exit_code = 2

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def one_line(self) -> str:
        text = " ".join(self.message.split())
        if self.hint:
            text += f" -- fix: {' '.join(self.hint.split())}"
        return text

    def __str__(self) -> str:
        return self.one_line()


class InputError(LimbscanError):
    """The user's input (folder, file, argument) is missing or invalid."""


class ConfigError(InputError):
    """A configuration file or value is invalid (names the key and the file)."""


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
