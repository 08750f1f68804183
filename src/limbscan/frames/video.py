"""Video probing and streaming decode through ffmpeg's rawvideo pipe.

Frames are never dumped to disk: :func:`stream_frames` yields them one at a
time from an ``ffmpeg -f rawvideo`` pipe. ffmpeg applies the rotation metadata
(display matrix / ``rotate`` tag) itself (autorotate is its default), so frames
come out upright; :func:`probe_video` reports the upright size accordingly.
"""

from __future__ import annotations

import json
import logging
import subprocess
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from limbscan.config import PipelineConfig
from limbscan.errors import InputError, ToolError
from limbscan.tools import find_tool

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VideoInfo:
    """What a video holds, as decoded (upright) frames."""

    path: Path
    width: int
    """Width of the upright frames (after rotation metadata)."""
    height: int
    """Height of the upright frames."""
    coded_width: int
    coded_height: int
    rotation: int
    """Rotation metadata in degrees (0, 90, 180, 270; counter-clockwise as ffprobe reports)."""
    fps: float
    n_frames: int | None
    """Frame count from the container (None when it does not say)."""
    duration_s: float | None


def _rate(text: str | None) -> float:
    if not text or text in ("0/0", "0"):
        return 0.0
    try:
        return float(Fraction(text))
    except (ValueError, ZeroDivisionError):
        return 0.0


def _unreadable(path: Path, detail: str) -> InputError:
    return InputError(f"video {path} cannot be read ({detail})",
                      "re-export or re-copy the video (H.264/H.265 in mp4/mov) or use photos instead")


def probe_video(path: Path) -> VideoInfo:
    """Size, rotation, frame rate and frame count of a video's first video stream."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"video {path} does not exist", "check the scan folder")
    if path.stat().st_size == 0:
        raise InputError(f"video {path} is empty (0 bytes)",
                         "copy the video again from the phone; the transfer failed")
    ffprobe = find_tool("ffprobe", required=False)
    if ffprobe is not None:
        return _probe_ffprobe(path, ffprobe)
    return _probe_pyav(path)


def _normal_rotation(value: float) -> int:
    return round(value / 90.0) * 90 % 360


def _upright(w: int, h: int, rotation: int) -> tuple[int, int]:
    return (h, w) if rotation in (90, 270) else (w, h)


def _probe_ffprobe(path: Path, ffprobe: Path) -> VideoInfo:
    argv = [str(ffprobe), "-v", "error", "-select_streams", "v:0", "-show_entries",
            "stream=width,height,avg_frame_rate,r_frame_rate,nb_frames,duration:"
            "stream_tags=rotate:stream_side_data:format=duration", "-of", "json", str(path)]
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise _unreadable(path, " ".join(proc.stderr.split())[-200:] or "ffprobe failed")
    try:
        data = json.loads(proc.stdout)
    except json.JSONDecodeError as exc:
        raise _unreadable(path, "ffprobe gave no description") from exc
    streams = data.get("streams") or []
    if not streams:
        raise _unreadable(path, "no video stream")
    st = streams[0]
    w, h = int(st.get("width") or 0), int(st.get("height") or 0)
    if w <= 0 or h <= 0:
        raise _unreadable(path, "the video stream has no frame size")
    rotation = 0.0
    for sd in st.get("side_data_list") or []:
        if "rotation" in sd:
            rotation = float(sd["rotation"])
    if not rotation and "rotate" in (st.get("tags") or {}):
        rotation = -float(st["tags"]["rotate"])  # the tag is clockwise, side data counter-clockwise
    rot = _normal_rotation(rotation)
    fps = _rate(st.get("avg_frame_rate")) or _rate(st.get("r_frame_rate"))
    nb = st.get("nb_frames")
    dur = st.get("duration") or (data.get("format") or {}).get("duration")
    uw, uh = _upright(w, h, rot)
    return VideoInfo(path, uw, uh, w, h, rot, fps,
                     int(nb) if nb and str(nb).isdigit() and int(nb) > 0 else None,
                     float(dur) if dur not in (None, "N/A") else None)


def _probe_pyav(path: Path) -> VideoInfo:
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise _unreadable(path, "no video stream")
            stream = container.streams.video[0]
            w, h = stream.codec_context.width, stream.codec_context.height
            fps = float(stream.average_rate or 0.0)
            n = int(stream.frames or 0) or None
            dur = (float(stream.duration * stream.time_base)
                   if stream.duration is not None and stream.time_base else None)
            rotation = 0
            for frame in container.decode(stream):
                rotation = _normal_rotation(float(getattr(frame, "rotation", 0) or 0))
                break
    except av.FFmpegError as exc:
        raise _unreadable(path, str(exc)) from exc
    if w <= 0 or h <= 0:
        raise _unreadable(path, "the video stream has no frame size")
    uw, uh = _upright(w, h, rotation)
    return VideoInfo(path, uw, uh, w, h, rotation, fps, n, dur)


def scaled_size(width: int, height: int, target_width: int) -> tuple[int, int]:
    """Size with width at most ``target_width`` keeping the aspect ratio (even numbers)."""
    if target_width <= 0 or target_width >= width:
        return width, height
    w = max(2, round(target_width / 2) * 2)
    h = max(2, round(height * w / width / 2) * 2)
    return w, h


def select_expression(indices: Sequence[int]) -> str:
    """ffmpeg ``select`` expression true on the given frame indices: a balanced sum of
    ``eq(n,i)`` terms (a flat sum of more than about a hundred fails to parse)."""
    terms = [f"eq(n\\,{int(i)})" for i in indices]
    while len(terms) > 1:
        terms = [f"({terms[k]}+{terms[k + 1]})" if k + 1 < len(terms) else terms[k]
                 for k in range(0, len(terms), 2)]
    return terms[0] if terms else "0"


def stream_frames(info: VideoInfo, size: tuple[int, int] | None = None, gray: bool = False,
                  select: Sequence[int] | None = None, log_path: Path | None = None,
                  threads: int = 0, keyframes_only: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Decode upright frames one at a time: yields ``(source frame index, image)``.

    ``size`` scales the frames (``(w, h)``) inside ffmpeg; ``gray`` gives 8-bit grey
    images, otherwise BGR. ``select`` decodes everything but passes on only the given
    source frame indices (in increasing order). ``keyframes_only`` decodes the keyframes
    alone (``-skip_frame nokey``); the index is then the keyframe's ordinal.
    """
    ffmpeg = find_tool("ffmpeg")
    w, h = size or (info.width, info.height)
    filters: list[str] = []
    wanted: list[int] | None = None
    if select is not None:
        wanted = sorted(set(int(i) for i in select))
        if not wanted:
            return
        filters.append(f"select='{select_expression(wanted)}'")
    if (w, h) != (info.width, info.height):
        filters.append(f"scale={w}:{h}:flags=area")
    argv = [str(ffmpeg), "-nostdin", "-v", "error", "-threads", str(threads),
            *(["-skip_frame", "nokey"] if keyframes_only else []), "-i", str(info.path)]
    if filters:
        argv += ["-vf", ",".join(filters)]
    argv += ["-fps_mode", "passthrough", "-an", "-sn", "-f", "rawvideo",
             "-pix_fmt", "gray" if gray else "bgr24", "-"]
    frame_bytes = w * h * (1 if gray else 3)
    log.debug("decoding: %s", " ".join(argv))
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr_pipe = proc.stdout, proc.stderr
    if stdout is None or stderr_pipe is None:
        raise RuntimeError("ffmpeg pipes were not opened")
    errors: list[bytes] = []
    reader = threading.Thread(target=lambda: errors.append(stderr_pipe.read()), daemon=True)
    reader.start()
    n = 0
    eof = False
    try:
        while True:
            buf = stdout.read(frame_bytes)
            if len(buf) < frame_bytes:
                eof = True
                break
            image = np.frombuffer(buf, np.uint8).reshape((h, w) if gray else (h, w, 3))
            index = wanted[n] if wanted is not None else n
            n += 1
            yield index, image
            if wanted is not None and n >= len(wanted):
                break
    finally:
        stdout.close()
        if not eof and proc.poll() is None:
            proc.terminate()
        rc = proc.wait()
        reader.join(timeout=5)
    stderr = b"".join(errors).decode(errors="replace")
    if log_path is not None and stderr:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a", encoding="utf-8") as f:
            f.write("$ " + " ".join(argv) + "\n" + stderr)
    finished_early = wanted is not None and n >= len(wanted)
    if rc != 0 and not finished_early:
        raise ToolError("ffmpeg", rc, log_path, stderr.splitlines()[-3:],
                        f"check that {info.path} plays; re-export it if it is damaged")
    if wanted is not None and n < len(wanted):
        raise ToolError("ffmpeg", rc, log_path,
                        [f"decoded {n} of {len(wanted)} selected frames", *stderr.splitlines()[-2:]],
                        f"the video {info.path} decodes differently on a second pass; re-export it")


def fingerprint(config: PipelineConfig) -> dict[str, str]:
    """The ffmpeg (and ffprobe) that decode the video: part of stage A's hash, since
    another decoder build can give other pixels."""
    out = {}
    for name in ("ffmpeg", "ffprobe"):
        tool = find_tool(name, required=False)
        if tool is None:
            out[name] = "absent"
            continue
        try:
            proc = subprocess.run([str(tool), "-version"], capture_output=True, text=True,
                                  timeout=30, check=False)
            out[name] = (proc.stdout.splitlines() or ["unknown"])[0][:120]
        except (OSError, subprocess.TimeoutExpired):
            out[name] = "unknown"
    return out
