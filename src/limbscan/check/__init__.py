"""Acquisition QA before the run (``limbscan check``), and the same section for the report.

:func:`check_scan` reads a scan folder's video (its keyframes when they sample the path
densely enough, else every frame, at the dense stage's size, scored as stage A scores them;
markers found in the sharpest frame of each of 240 slots) or photos, poses the cameras from a
quick map of the flat marker base in the marker frame and judges
the capture: coverage of view directions around the base centre (azimuth x elevation),
blur and exposure over time, marker visibility and distance. The verdict is OK or RETAKE,
with concrete advice; every limit comes from the pipeline config the run will use or is a
documented constant (:mod:`~limbscan.check.limits`).

:func:`work_section` computes the same section from a work folder (stage A's scores,
stage C's poses of the selected frames), for the HTML report.

Modules: :mod:`~limbscan.check.limits` (limits and their reasons),
:mod:`~limbscan.check.capture` (what is read), :mod:`~limbscan.check.sample` (reading a scan
folder), :mod:`~limbscan.check.video` (decoding as little of a video as the coverage
needs), :mod:`~limbscan.check.detect` (markers, edge blur), :mod:`~limbscan.check.plane`
(the quick map of the flat base and the poses),
:mod:`~limbscan.check.analyse` (figures), :mod:`~limbscan.check.verdict` (verdict and advice),
:mod:`~limbscan.check.plot` (the coverage picture), :mod:`~limbscan.check.work` (the work
folder's section).
"""

from __future__ import annotations

import time
from typing import Any

from limbscan.config import PipelineConfig
from limbscan.inputs import ScanInput

from .limits import CheckLimits
from .verdict import OK, RETAKE, summary_lines


def check_scan(scan_input: ScanInput, config: PipelineConfig) -> dict[str, Any]:
    """The acquisition check of a scan folder (JSON-ready dict; ``verdict`` OK or RETAKE)."""
    from .sample import read_stills
    from .verdict import assess
    from .video import read_video

    t0 = time.perf_counter()
    limits = CheckLimits.from_config(config)
    cap = (read_video(scan_input, limits, config.runtime.n_threads())
           if scan_input.kind == "video" else read_stills(scan_input, limits))
    section = assess(cap, limits)
    section["seconds"] = round(time.perf_counter() - t0, 2)
    return section


def work_section(scan: Any, config: PipelineConfig | None = None) -> dict[str, Any] | None:
    """The same section from a work folder (:class:`~limbscan.scanfolder.ScanFolder`), or None
    before stage C has run; see :mod:`~limbscan.check.work`."""
    from .work import work_section as _work

    return _work(scan, config)


__all__ = ["OK", "RETAKE", "CheckLimits", "check_scan", "summary_lines", "work_section"]
