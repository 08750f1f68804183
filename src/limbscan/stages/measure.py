"""Stage `measure`."""

from __future__ import annotations

from typing import Any

from limbscan.config import PipelineConfig
from limbscan.errors import NotImplementedStageError
from limbscan.inputs import ScanInput
from limbscan.scanfolder import ScanFolder


def measure(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    raise NotImplementedStageError("measure")
