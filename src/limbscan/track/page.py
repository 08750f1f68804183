"""The self-contained HTML page of ``limbscan track`` (pictures as PNG data URIs, every
user string escaped)."""

from __future__ import annotations

import base64
import html

from limbscan.track.analysis import Change, Track
from limbscan.track.mdc import SOCK_PLY_VOLUME_PCT, sock_ply

_CSS = """body{font-family:sans-serif;max-width:1300px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}
td.l,th.l{text-align:left}.change{background:#f8d7c4}.within{background:#d8f0d8}
.warn{background:#fff3c4;padding:.5em;border:1px solid #e0b000}img{max-width:100%}
.ref{font-weight:bold}small{color:#555}"""


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _num(x: float | None, digits: int = 2, sign: bool = False) -> str:
    if x is None:
        return "–"
    return f"{x:+.{digits}f}" if sign else f"{x:.{digits}f}"


def _change_cells(c: Change | None, unit_digits: int = 1, ply: bool = False) -> str:
    if c is None or c.pct is None:
        return '<td>–</td><td>–</td><td class="l">–</td>' + ("<td>–</td>" if ply else "")
    cls = "change" if c.verdict == "change" else "within"
    cells = (f"<td>{_num(c.delta, unit_digits, True)}</td><td>{_num(c.pct, 2, True)}</td>"
             f'<td class="l {cls}">{html.escape(c.verdict or "")}</td>')
    if ply:
        cells += f"<td>{_num(sock_ply(c.pct), 1, True)}</td>"
    return cells


def _summary(track: Track) -> str:
    e = html.escape
    head = ("<tr><th>#</th><th class=l>date</th><th class=l>scan</th><th>min since doffing</th>"
            "<th>sock ply</th><th>ROI volume (mL)</th><th>volume (mL)</th>"
            "<th>Δ prev (mL)</th><th>Δ prev (%)</th><th class=l>vs previous</th><th>ply</th>"
            "<th>Δ ref (mL)</th><th>Δ ref (%)</th><th class=l>vs reference</th><th>ply</th>"
            "<th>map P5 / P95 (mm)</th><th>align fitness</th></tr>")
    rows = []
    for i, r in enumerate(track.results):
        s = r.scan
        ref = i == track.reference_index
        m = r.map_stats
        mp = f"{_num(m.get('p05_mm'), 2, True)} / {_num(m.get('p95_mm'), 2, True)}" if m else "–"
        rows.append(
            f'<tr class="{"ref" if ref else ""}"><td>{i + 1}</td><td class=l>{e(s.spec.date_text)}</td>'
            f"<td class=l>{e(s.label)}{' (reference)' if ref else ''}</td>"
            f"<td>{_num(s.spec.minutes_since_doffing, 0)}</td><td>{_num(s.spec.sock_ply, 0)}</td>"
            f"<td>{_num(r.figures.get('roi_volume_ml'))}</td><td>{_num(r.figures.get('volume_ml'))}</td>"
            f"{_change_cells(r.vs_previous.get('roi_volume_ml'), 2, True)}"
            f"{_change_cells(None if ref else r.vs_reference.get('roi_volume_ml'), 2, True)}"
            f"<td>{mp}</td><td>{r.registration.fitness:.3f}</td></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _levels(track: Track) -> str:
    e = html.escape
    head = "<tr><th class=l>level</th><th>from distal end (mm)</th>" + "".join(
        f"<th>{e(r.scan.label)}</th>" for r in track.results) + "</tr>"
    rows = []
    for name, h in track.levels:
        for key, what in (("perimeter", "perimeter"), ("width_ml", "ML width"), ("width_ap", "AP width")):
            cells = []
            for i, r in enumerate(track.results):
                v = r.figures.get(f"{key}_{name}_mm")
                c = r.vs_reference.get(f"{key}_{name}_mm")
                if i == track.reference_index or c is None or c.pct is None:
                    cells.append(f"<td>{_num(v, 1)}</td>")
                else:
                    cls = "change" if c.verdict == "change" else "within"
                    cells.append(f'<td class="{cls}">{_num(v, 1)} <small>({c.pct:+.2f} %)</small></td>')
            rows.append(f"<tr><td class=l>{e(name)} {what} (mm)</td>"
                        f"<td>{track.distal_height_mm - h:.0f}</td>{''.join(cells)}</tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def track_html(track: Track, pictures: dict[str, bytes], viewer_html: str | None = None) -> str:
    """The page. ``viewer_html``: an interactive 3D viewer of the change map (e.g. from
    ``limbscan.viewer``), placed in the section ``id="viewer"``; None leaves it empty."""
    e = html.escape
    o = track.options
    ref = track.results[track.reference_index].scan
    subjects = sorted({str(r.scan.info["subject"]) for r in track.results if r.scan.info.get("subject")})
    warn = "".join(f'<p class="warn">{e(w)}</p>' for w in track.warnings)
    maps = "".join(f"<h3>{e(r.scan.label)} ({e(r.scan.spec.date_text)})</h3>"
                   + _img(pictures[r.scan.label], f"change map of {r.scan.label}")
                   for r in track.results if r.scan.label in pictures and r.change_mm is not None)
    viewer = viewer_html if viewer_html is not None else "<!-- 3D viewer of the change map -->"
    roi = ("the whole mesh" if track.roi_mask.all() else
           f"above the cut at height {track.cut_height_mm:.1f} mm")
    how = {"plane": "in the marker plane (x, y shift and rotation about z)",
           "full": "rigid, six degrees of freedom"}
    align = (f"{how.get(track.align, track.align)}, on the proximal band up to height "
             f"{track.band_top_mm:.1f} mm of the reference ({o.band_fraction:.0%} of the ROI above "
             "the cut)" if track.align != "none" else "none (the meshes share one frame)")
    return f"""<!DOCTYPE html><html><head><meta charset="utf-8">
<title>limbscan track: {e(ref.label)}</title><style>{_CSS}</style></head><body>
<h1>limbscan track</h1>
<p>{len(track.results)} scans{(" of " + e(", ".join(subjects))) if subjects else ""};
reference <b>{e(ref.label)}</b> ({e(ref.spec.date_text)}). ROI: {e(roi)} of the reference
({e(o.axis)} axis). Alignment: {e(align)}.</p>
<p>A change counts when it exceeds the minimal detectable change (MDC95): volume
{o.mdc.volume_pct:g} %, perimeters and widths {o.mdc.perimeter_pct:g} %, surface
{o.mdc.surface_mm:g} mm. <small>Source: {e(o.mdc.source)}.</small> One sock ply ≈
{SOCK_PLY_VOLUME_PCT:g} % of volume (Sanders 2007): + = the limb grew by that many plies.</p>
{warn}
<h2>Volume</h2>{_summary(track)}
<h2>Trend</h2>{_img(pictures["trend"], "trend plot")}
<h2>Levels</h2><p>At fixed distances from the reference's distal end, measured on the
same planes of every aligned scan; in brackets the change from the reference.</p>{_levels(track)}
<h2>Change maps</h2><p>Distance from the reference surface along its outward normal to each
scan (+ = grew, red; − = shrank, blue), on the reference's ROI.</p>{maps}
<section id="viewer">{viewer}</section>
</body></html>
"""

