"""Shared fixtures: synthetic scans rendered once per test session (or reused from a cache).

``synth_scan(phantom, preset="ci", seed=0, **synth_options)`` returns the folder of a scan
rendered by the real ``limbscan synth``. Set ``LIMBSCAN_TEST_CACHE`` to a folder to keep
rendered scans between sessions (CI renders them afresh).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="session")
def synth_scan(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    cache_env = os.environ.get("LIMBSCAN_TEST_CACHE")
    cache = Path(cache_env) if cache_env else tmp_path_factory.mktemp("synth-cache")

    def make(phantom: str = "tt-conical", preset: str = "ci", seed: int = 0, **overrides: Any) -> Path:
        from limbscan.inputs import InputFolder
        from limbscan.synth import synthesize

        name = phantom.replace(":", "_").replace("/", "_")
        extra = "".join(f"-{k}{v}" for k, v in sorted(overrides.items())).replace(" ", "")
        out = cache / f"{name}-{preset}-{seed}{extra}"
        if not InputFolder(out).has_ground_truth():
            synthesize(phantom, out, preset=preset, seed=seed, **overrides)
        return out

    return make
