"""H.264 video (PyAV's bundled libx264) and JPEG stills.

With a fixed thread count, x264 output is byte-identical across runs.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from limbscan.errors import MissingToolError
from limbscan.fileio import write_bytes


class VideoWriter:
    """Streams RGB uint8 frames into an H.264 mp4 (yuv420p, constant frame rate)."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int = 18,
                 preset: str = "fast", threads: int = 2) -> None:
        try:
            import av
        except ImportError as exc:  # pragma: no cover - dependency of the project
            raise MissingToolError("PyAV is not installed", "pip install av") from exc
        self._av = av
        self.path = Path(path)
        self.container: Any = av.open(str(self.path), mode="w")
        stream: Any = self.container.add_stream("libx264", rate=fps)
        stream.width, stream.height = width, height
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        stream.codec_context.thread_count = threads
        stream.options = {"crf": str(crf), "preset": preset, "bf": "2",
                          "x264-params": f"keyint={fps}:min-keyint={fps}:scenecut=0"}
        self.stream = stream
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.count
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.count += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.container.close()


def write_jpeg(path: Path, rgb: np.ndarray, quality: int = 92) -> None:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError(f"could not encode {path}")
    write_bytes(path, buf.tobytes())
