"""Peak memory of a block of work (per stage in the runner, per backend in stage E)."""

from __future__ import annotations

import resource
import threading
from pathlib import Path


class PeakMemory:
    """Peak resident memory of this process (and finished children) during a block.

    Resets the kernel's high-water mark through ``/proc/self/clear_refs`` where
    allowed; otherwise samples ``VmRSS`` in a background thread.
    """

    def __init__(self) -> None:
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_ok = False

    @staticmethod
    def _status(field: str) -> float:
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith(field + ":"):
                    return float(line.split()[1]) / 1024.0
        except OSError:
            pass
        return 0.0

    def __enter__(self) -> PeakMemory:
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self._reset_ok = True
        except OSError:
            self._reset_ok = False
        self._children_before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        self._sampled = self._status("VmRSS")
        if not self._reset_ok:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.05):
            self._sampled = max(self._sampled, self._status("VmRSS"))

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        own = self._status("VmHWM") if self._reset_ok else self._sampled
        children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        child_peak = children if children > self._children_before else 0.0
        self.peak_mb = max(own, child_peak)
