"""Reports of the validation commands: a console pass/fail table and a self-contained
HTML page (pictures embedded as PNG data URIs; every user string escaped)."""

from __future__ import annotations

import base64
import html
from typing import Any

import numpy as np

from limbscan.validation.accuracy import Comparison
from limbscan.validation.render import perimeter_plot, render_views
from limbscan.validation.thresholds import ACCURACY_THRESHOLDS
from limbscan.viewer import colorbar_html, values_to_colors, viewer_html, viewer_library_html


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        if not np.isfinite(value):
            return "n/a"
        return f"{value:.{digits}f}"
    return str(value)


def _verdict(passed: bool | None) -> str:
    return {True: "PASS", False: "FAIL", None: "n/a"}[passed]


def checks_table(checks: list[dict[str, Any]]) -> str:
    """Plain-text table: metric, value, rule, verdict."""
    rows = [("metric", "value", "threshold", "result")]
    for c in checks:
        rows.append((c["label"], f"{_fmt(c['value'])} {c['unit']}".strip(), c["rule"], _verdict(c["passed"])))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def compare_summary(comp: Comparison) -> str:
    """The console report of ``limbscan compare``."""
    r = comp.registration
    f = comp.figures()
    head = [
        f"test      {comp.test_name}",
        f"reference {comp.ref_name}",
        f"alignment {r.coarse}: ICP fitness {r.fitness:.3f}, inlier RMSE {r.inlier_rmse_mm:.3f} mm"
        + ("" if r.converged else "  ** NOT CONVERGED **"),
        f"ROI       cut at height {comp.cut_height_mm:.1f} mm ({comp.options.axis} axis), "
        f"{f['n_reference_points']} reference vertices, {100 * f['matched_fraction']:.1f}% matched",
    ]
    if f["volume_ref_ml"] is not None and f["volume_test_ml"] is not None:
        head.append(f"volume    test {f['volume_test_ml']:.2f} mL, reference {f['volume_ref_ml']:.2f} mL")
    out = "\n".join(head) + "\n\n" + checks_table(comp.checks())
    for w in comp.warnings:
        out += f"\nWARNING: {w}"
    out += f"\n\nresult: {'PASS' if comp.passed else 'FAIL'} (all clinical thresholds"
    out += " met)" if comp.passed else " not met, or the alignment did not converge)"
    return out


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


_CSS = """body{font-family:sans-serif;max-width:1300px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}
.PASS{background:#d8f5d8}.FAIL{background:#f8d0d0}
.warn{background:#fff3c4;padding:.5em;border:1px solid #e0b000}
img{max-width:100%}code{font-size:90%}"""


def _deviation_viewer(comp: Comparison, lim: float) -> str:
    """The test mesh in 3D (axial frame, limb axis up), coloured as the heat-map."""
    mesh = comp.test_aligned.copy()
    mesh.apply_transform(comp.frame)
    colors = values_to_colors(comp.surface.test_signed_mm, "coolwarm", -lim, lim)
    bar = colorbar_html("coolwarm", -lim, lim, "signed deviation (mm), grey = outside the ROI")
    return "<h2>Deviation in 3D</h2>" + viewer_html(mesh, colors, caption=bar)


def compare_html(comp: Comparison) -> str:
    """Self-contained HTML report of one comparison."""
    e = html.escape
    f = comp.figures()
    rows = "".join(
        f'<tr class="{_verdict(c["passed"])}"><td>{e(c["label"])}</td>'
        f"<td>{e(_fmt(c['value']))} {e(c['unit'])}"
        f"</td><td>{e(c['rule'])}</td><td>{_verdict(c['passed'])}</td></tr>"
        for c in comp.checks()
    )
    warn = "".join(f'<p class="warn">{e(w)}</p>' for w in comp.warnings)
    lim = max(abs(th.limit) for th in ACCURACY_THRESHOLDS if th.key == "hausdorff_mm")
    heat = render_views(
        comp.test_aligned,
        comp.surface.test_signed_mm,
        comp.frame,
        "test surface: signed distance to the reference (outside = positive)",
        "deviation (mm)",
        cmap="coolwarm",
        vmin=-lim,
        vmax=lim,
    )
    parts = [f"<h2>Deviation heat-map</h2>{_img(heat, 'deviation heat-map')}", _deviation_viewer(comp, lim)]
    if comp.ref_measurements and comp.test_measurements:
        rs, ts = comp.ref_measurements.slices, comp.test_measurements.slices
        png = perimeter_plot(
            [s.height_mm for s in rs],
            [s.perimeter_mm for s in rs],
            [s.perimeter_mm for s in ts],
            comp.perimeter_errors_pct,
            1.0,
            "perimeters at the reference's slice heights",
        )
        srows = "".join(
            f"<tr><td>{r.height_mm:.1f}</td><td>{r.perimeter_mm:.2f}</td><td>{t.perimeter_mm:.2f}"
            f"</td><td>{p:+.3f}</td></tr>"
            for r, t, p in zip(rs, ts, comp.perimeter_errors_pct, strict=True)
        )
        parts.append(
            f"<h2>Perimeters</h2>{_img(png, 'perimeter comparison')}<table><tr><th>height (mm)</th>"
            f"<th>reference (mm)</th><th>test (mm)</th><th>error (%)</th></tr>{srows}</table>"
        )
    reg = comp.registration
    transform = "\n".join(" ".join(f"{x: .6f}" for x in row) for row in np.asarray(reg.transform))
    verdict = "PASS" if comp.passed else "FAIL"
    return f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>limbscan compare: {e(comp.test_name)}</title>
<style>{_CSS}</style></head><body>
<h1>limbscan compare</h1>
<p>test <code>{e(comp.test_name)}</code><br>reference <code>{e(comp.ref_name)}</code></p>
<p class="{verdict}"><b>result: {verdict}</b></p>{warn}
<table><tr><th>metric</th><th>value</th><th>threshold</th><th>result</th></tr>{rows}</table>
<p>ROI: cut at height {comp.cut_height_mm:.1f} mm of the reference ({e(comp.options.axis)} axis);
{f["n_reference_points"]} reference vertices, {100 * f["matched_fraction"]:.1f}% matched.
Volumes: test {e(_fmt(f["volume_test_ml"], 2))} mL, reference {e(_fmt(f["volume_ref_ml"], 2))} mL.</p>
<h2>Alignment</h2><p>start: {e(reg.coarse)}; ICP fitness {reg.fitness:.3f};
inlier RMSE {reg.inlier_rmse_mm:.4f} mm
(correspondences within {reg.max_distance_mm:.2f} mm)</p><pre>{e(transform)}</pre>
{"".join(parts)}
{viewer_library_html()}
</body></html>
"""
