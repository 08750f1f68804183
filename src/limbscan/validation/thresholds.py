"""Clinical acceptance thresholds of the method paper (2.2.4, after Cutti et al.)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

Comparison = Literal["abs_le", "le", "lt"]


@dataclass(frozen=True)
class Threshold:
    key: str
    """Metric key in the compare/repeatability JSON."""
    label: str
    limit: float
    comparison: Comparison
    unit: str

    def passes(self, value: float | None) -> bool | None:
        """True/False, or None when the metric is missing or not finite."""
        if value is None or not math.isfinite(value):
            return None
        if self.comparison == "abs_le":
            return abs(value) <= self.limit
        if self.comparison == "le":
            return value <= self.limit
        return value < self.limit

    @property
    def rule(self) -> str:
        sym = {"abs_le": "|x| ≤", "le": "≤", "lt": "<"}[self.comparison]
        return f"{sym} {self.limit:g} {self.unit}".strip()


ACCURACY_THRESHOLDS: tuple[Threshold, ...] = (
    Threshold("mre_mm", "MRE", 0.25, "abs_le", "mm"),
    Threshold("iqr_mm", "IQR", 0.4, "le", "mm"),
    Threshold("rmse_mm", "RMSE", 1.0, "lt", "mm"),
    Threshold("hausdorff_mm", "Hausdorff", 1.8, "le", "mm"),
    Threshold("mae_deg", "MAE", 4.0, "lt", "°"),
    Threshold("volume_error_pct", "VErel", 1.0, "abs_le", "%"),
    Threshold("perimeter_error_pct", "perimeter error (mean of slices)", 1.0, "abs_le", "%"),
    Threshold("perimeter_error_max_abs_pct", "perimeter error (worst slice)", 1.0, "le", "%"),
)
"""Per-scan accuracy thresholds applied by ``limbscan compare``."""

BIAS_LIMIT_PCT = 1.0
"""|bias| of volume and perimeter errors over repeats (%)."""
MDC_LIMIT_PCT = 3.5
"""Minimal detectable change of volume and perimeter (%)."""

REPEAT_THRESHOLDS: tuple[Threshold, ...] = (
    Threshold("volume_bias_pct", "volume bias", BIAS_LIMIT_PCT, "abs_le", "%"),
    Threshold("perimeter_bias_pct", "perimeter bias", BIAS_LIMIT_PCT, "abs_le", "%"),
    Threshold("volume_mdc_pct", "volume MDC95", MDC_LIMIT_PCT, "lt", "%"),
    Threshold("perimeter_mdc_pct", "perimeter MDC95", MDC_LIMIT_PCT, "lt", "%"),
)
"""Thresholds on a set of repeats (``limbscan repeatability``, ``limbscan study``)."""


def evaluate(metrics: dict[str, Any], thresholds: tuple[Threshold, ...]) -> list[dict[str, Any]]:
    """One row per threshold: key, label, value, rule, passed (None = not measured)."""
    rows = []
    for th in thresholds:
        value = metrics.get(th.key)
        v = float(value) if isinstance(value, (int, float)) else None
        rows.append(
            {
                "key": th.key,
                "label": th.label,
                "value": v,
                "unit": th.unit,
                "rule": th.rule,
                "limit": th.limit,
                "passed": th.passes(v),
            }
        )
    return rows
