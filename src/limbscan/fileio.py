"""Atomic file and folder writes, JSON helpers and the bounded YAML reader.

Every artefact is written to a temporary name in the same folder and then renamed
with :func:`os.replace`, so an interrupted run never leaves a truncated file that
a later run would trust.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from limbscan.errors import ConfigError


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                    dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_json_default, allow_nan=False) + "\n")


def read_json(path: Path) -> Any:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def read_json_dict(path: Path) -> dict[str, Any] | None:
    """A JSON object from ``path``, or None when it is missing, unreadable or not an object."""
    try:
        data = read_json(path)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_image(path: Path, image: np.ndarray) -> None:
    """Write an image with OpenCV atomically (format from the suffix)."""
    import cv2

    ok, buf = cv2.imencode(Path(path).suffix, image)
    if not ok:
        raise OSError(f"could not encode image {path}")
    write_bytes(path, buf.tobytes())


def replace_dir(src: Path, dst: Path) -> None:
    """Move a finished folder ``src`` onto ``dst`` (removing an old ``dst``)."""
    if dst.exists():
        trash = dst.with_name(f".{dst.name}.old")
        if trash.exists():
            shutil.rmtree(trash)
        os.replace(dst, trash)
        os.replace(src, dst)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(src, dst)


MAX_YAML_BYTES = 1 << 20
"""A scan.yaml, camera.yaml or config file is a few hundred bytes; more is not one."""


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with a budget: at most 10 aliases and 40 levels of nesting, so
    a few hundred bytes of YAML cannot expand into gigabytes (an alias bomb) anywhere."""

    MAX_ALIASES = 10
    MAX_DEPTH = 40

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > self.MAX_ALIASES:
                raise yaml.YAMLError(f"more than {self.MAX_ALIASES} aliases")
        self._depth += 1
        try:
            if self._depth > self.MAX_DEPTH:
                raise yaml.YAMLError(f"nested deeper than {self.MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """Where and what, without echoing the file's text."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        mark = exc.problem_mark
        return f"{exc.problem or exc.context} (line {mark.line + 1}, column {mark.column + 1})"
    return str(exc)


def load_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML mapping (UTF-8, at most 1 MiB, a bounded number of aliases and levels);
    a syntax error, another encoding or a non-mapping is a ConfigError."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:
            raise ConfigError(f"{path} is {size} bytes, too large for a YAML settings file",
                              "give the scan's own small YAML file")
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path} is not UTF-8 text (byte {exc.start})",
                          "save it as UTF-8 plain text") from exc
    try:
        data = yaml.load(text, Loader=_BoundedLoader)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {_yaml_problem(exc)}",
                          "fix the file (plain YAML mappings, no aliases needed)") from exc
    except RecursionError as exc:
        raise ConfigError(f"{path}: invalid YAML: nested too deeply") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data
