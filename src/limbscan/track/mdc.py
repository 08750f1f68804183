"""The minimal detectable change (MDC95) a series' changes are judged against, and the
sock-ply equivalent of a volume change."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from limbscan.errors import InputError
from limbscan.fileio import read_json_dict

SOCK_PLY_VOLUME_PCT = 1.1
"""One sock ply is about 1.1 % of residual-limb volume (Sanders et al. 2007)."""
SETTLING_MINUTES = 8.0
"""95 % of the volume rise after the socket comes off happens within 8 minutes."""


@dataclass(frozen=True)
class Mdc:
    """MDC95 (1.96·√2·SD) of the figures the series reports."""

    volume_pct: float
    """Of the (ROI) volume, in %."""
    perimeter_pct: float
    """Of perimeters, in %; widths use it too (no separate figure exists)."""
    surface_mm: float
    """Of the per-vertex surface distance, in mm (the change map)."""
    source: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


PROJECT_MDC = Mdc(
    volume_pct=0.14,
    perimeter_pct=0.08,
    surface_mm=0.245,
    source="limbscan's repeatability of 5 synthetic 1080p video scans (30 s) of the tt-conical "
    "phantom, bench/repeatability_tt-conical-video30s.json (docs/stages/validation.md); "
    "real limbs repeat worse: measure your own with 'limbscan repeatability' and pass "
    "--repeatability, or give --mdc-percent",
)
"""The project's measured repeatability (``video`` preset), the default."""


def mdc_from_percent(percent: float, surface_mm: float | None = None) -> Mdc:
    """One MDC in % for volumes, perimeters and widths (``--mdc-percent``)."""
    if not (math.isfinite(percent) and 0 < percent < 100):
        raise InputError(f"--mdc-percent must be between 0 and 100, got {percent}",
                         "give the minimal detectable change in %, e.g. --mdc-percent 1.5")
    surf = PROJECT_MDC.surface_mm if surface_mm is None else surface_mm
    return Mdc(percent, percent, surf, "--mdc-percent")


def mdc_from_repeatability(path: Path) -> Mdc:
    """The MDCs of a ``limbscan repeatability --json`` file."""
    data = read_json_dict(Path(path))
    if data is None:
        raise InputError(f"cannot read the repeatability file {path}",
                         "give the JSON that 'limbscan repeatability --json' wrote")
    fig = data.get("figures")
    values = [fig.get(k) if isinstance(fig, dict) else None
              for k in ("volume_mdc_pct", "perimeter_mdc_pct", "mdc_mm")]
    if not all(isinstance(v, int | float) and math.isfinite(v) and v > 0 for v in values):
        raise InputError(f"{path} has no volume, perimeter and surface MDC "
                         "(figures.volume_mdc_pct, perimeter_mdc_pct, mdc_mm)",
                         "give the JSON that 'limbscan repeatability --json' wrote")
    vol, per, surf = (float(v) for v in values)  # type: ignore[arg-type]
    return Mdc(vol, per, surf, f"limbscan repeatability: {path}")


def verdict(pct: float | None, mdc_pct: float) -> str | None:
    """"change" when ``|pct|`` exceeds the MDC, else "within measurement error"."""
    if pct is None or not math.isfinite(pct):
        return None
    return "change" if abs(pct) > mdc_pct else "within measurement error"


def sock_ply(volume_pct: float | None) -> float | None:
    """A volume change in sock plies (+: the limb grew by that many plies: take plies off)."""
    return None if volume_pct is None else volume_pct / SOCK_PLY_VOLUME_PCT
