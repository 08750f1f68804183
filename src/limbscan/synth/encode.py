"""H.264 video (ffmpeg's libx264, fed raw frames through a pipe) and JPEG stills.

PyAV's in-process libx264 gave different bytes on reruns for frame heights that
are not multiples of 16 (540, 1080); the ffmpeg program with one thread and
``-bitexact`` is byte-identical across runs.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from types import TracebackType
from typing import IO

import cv2
import numpy as np

from limbscan.errors import ToolError
from limbscan.fileio import write_bytes
from limbscan.tools import find_tool, tail


class VideoWriter:
    """Streams RGB uint8 frames into an H.264 mp4 (yuv420p, constant frame rate)."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int = 18,
                 preset: str = "fast", threads: int = 1) -> None:
        ffmpeg = find_tool("ffmpeg")
        self.path = Path(path)
        self.width, self.height = width, height
        self.log_path = self.path.with_name(f".{self.path.stem}.ffmpeg.log")
        argv = [str(ffmpeg), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
                "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", str(fps),
                "-i", "pipe:0", "-an", "-c:v", "libx264", "-preset", preset, "-crf", str(crf),
                "-threads", str(threads),
                "-x264-params", f"keyint={fps}:min-keyint={fps}:scenecut=0:threads={threads}",
                "-bf", "2", "-pix_fmt", "yuv420p", "-bitexact", "-map_metadata", "-1",
                "-movflags", "+faststart", "-f", "mp4", str(self.path)]
        self._log: IO[bytes] = open(self.log_path, "wb")
        self.argv = argv
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=self._log, stderr=subprocess.STDOUT)
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"frame of shape {rgb.shape} {rgb.dtype}, expected ({self.height}, "
                             f"{self.width}, 3) uint8")
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(np.ascontiguousarray(rgb).tobytes())
        except BrokenPipeError as exc:
            self.proc.wait()
            self._log.close()
            raise ToolError("ffmpeg", self.proc.returncode, self.log_path, tail(self.log_path)) from exc
        self.count += 1

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        code = self.proc.wait()
        self._log.close()
        if code != 0:
            raise ToolError("ffmpeg", code, self.log_path, tail(self.log_path))
        self.log_path.unlink(missing_ok=True)

    def abort(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_jpeg(path: Path, rgb: np.ndarray, quality: int = 92) -> None:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError(f"could not encode {path}")
    write_bytes(path, buf.tobytes())
