"""External programs: found before any work starts, run with argument lists.

Every run's output goes to a log file; a non-zero exit raises
:class:`~limbscan.errors.ToolError` with the tool, exit code, log path and the
log's last lines.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from limbscan.errors import MissingToolError, ToolError

log = logging.getLogger(__name__)

INSTALL_HINTS: dict[str, str] = {
    "ffmpeg": "install it with 'apt-get install -y ffmpeg' (or pip install imageio-ffmpeg)",
    "ffprobe": "install it with 'apt-get install -y ffmpeg'",
    "DensifyPointCloud": "build OpenMVS 2.3 into the cache folder with scripts/build_openmvs.sh "
                         "(or put its bin folder in OPENMVS_BIN or on PATH), or set "
                         "dense.backend: builtin",
    "InterfaceCOLMAP": "build OpenMVS 2.3 with scripts/build_openmvs.sh (or set OPENMVS_BIN)",
    "ReconstructMesh": "build OpenMVS 2.3 with scripts/build_openmvs.sh (or set OPENMVS_BIN)",
    "RefineMesh": "build OpenMVS 2.3 with scripts/build_openmvs.sh (or set OPENMVS_BIN)",
    "chromium": "install it with 'apt-get install -y chromium'",
}


def cache_dir() -> Path:
    """limbscan's cache folder for things built on this machine (e.g. OpenMVS):
    ``$LIMBSCAN_CACHE``, else ``$XDG_CACHE_HOME/limbscan``, else ``~/.cache/limbscan``."""
    env = os.environ.get("LIMBSCAN_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "limbscan"


def find_tool(name: str, extra_dirs: Sequence[str | Path] = (), required: bool = True
              ) -> Path | None:
    """Locate ``name`` in ``extra_dirs`` then on PATH; raise with an install hint if absent."""
    for d in extra_dirs:
        candidate = Path(d) / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    found = shutil.which(name)
    if found:
        return Path(found)
    if name == "ffmpeg":
        try:
            import imageio_ffmpeg

            return Path(imageio_ffmpeg.get_ffmpeg_exe())
        except (ImportError, RuntimeError):
            pass
    if required:
        raise MissingToolError(f"'{name}' was not found on PATH",
                               INSTALL_HINTS.get(name, f"install {name} and put it on PATH"))
    return None


def tail(path: Path, n: int = 20) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def run_tool(args: Sequence[str | Path], log_path: Path, cwd: Path | None = None,
             env: dict[str, str] | None = None, timeout: float | None = None) -> None:
    """Run an external program (argument list, never a shell string), logging to ``log_path``."""
    argv = [str(a) for a in args]
    tool = Path(argv[0]).name
    log_path.parent.mkdir(parents=True, exist_ok=True)
    full_env = dict(os.environ)
    if env:
        full_env.update(env)
    log.debug("running %s (log %s)", " ".join(argv), log_path)
    with open(log_path, "ab") as out:
        out.write(("$ " + " ".join(argv) + "\n").encode())
        out.flush()
        try:
            proc = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT, cwd=cwd,
                                  env=full_env, timeout=timeout, check=False)
        except FileNotFoundError as exc:
            raise MissingToolError(f"'{argv[0]}' could not be started",
                                   INSTALL_HINTS.get(tool, f"install {tool}")) from exc
        except subprocess.TimeoutExpired as exc:
            raise ToolError(tool, -1, log_path, tail(log_path),
                            f"it ran longer than {timeout} s") from exc
    if proc.returncode != 0:
        raise ToolError(tool, proc.returncode, log_path, tail(log_path))


@contextlib.contextmanager
def native_stderr_to(path: Path) -> Iterator[None]:
    """Send what native libraries print to the process's stderr (file descriptor 2, e.g.
    COLMAP's bundle-adjustment reports, which bypass glog's own settings) to ``path``;
    Python's own stderr, so the console log and the progress bars, stays where it was."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to redirect
        yield
        return
    console = os.fdopen(saved, "w", buffering=1, encoding="utf-8", errors="replace")
    handlers = [h for h in logging.getLogger("limbscan").handlers
                if isinstance(h, logging.StreamHandler) and getattr(h, "_limbscan_console", False)]
    # swap the streams without flushing the old ones (one may be closed already, e.g. a
    # captured stream of an earlier test)
    old_streams = [_swap_stream(h, console) for h in handlers]
    old_stderr = sys.stderr
    with contextlib.suppress(ValueError, OSError):
        sys.stderr.flush()
    with open(path, "ab") as log_file:
        os.dup2(log_file.fileno(), 2)
        sys.stderr = console
        try:
            yield
        finally:
            sys.stderr = old_stderr
            os.dup2(saved, 2)
            for h, old in zip(handlers, old_streams, strict=True):
                _swap_stream(h, old)
            console.close()


def _swap_stream(handler: logging.StreamHandler, stream: Any) -> Any:
    handler.acquire()
    try:
        old, handler.stream = handler.stream, stream
    finally:
        handler.release()
    return old
