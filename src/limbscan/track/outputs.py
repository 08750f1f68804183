"""What ``limbscan track`` writes into its output folder: the change maps (coloured PLY of
the reference mesh and pictures), the trend plot and the JSON (the CSV and the HTML page
are written from :func:`~limbscan.track.analysis.summary_rows` and
:mod:`limbscan.track.page`)."""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limbscan.fileio import write_bytes, write_json
from limbscan.meshio import write_mesh
from limbscan.track.analysis import ScanResult, Track, track_json


@dataclass(frozen=True)
class TrackFolder:
    """The output folder of ``limbscan track`` (``--out DIR``)::

        track.json   every figure, the options, the MDC and its source
        track.csv    one row per scan
        track.html   the page: tables, trend plot, change maps (self-contained)
        trend.png    volume and perimeter change against the date
        change_maps/NN_LABEL.ply  the reference mesh coloured by scan NN's change
                                  (vertex property change_mm, NaN outside the ROI)
        change_maps/NN_LABEL.png  the same from four sides
    """

    root: Path

    @property
    def json(self) -> Path:
        return self.root / "track.json"

    @property
    def csv(self) -> Path:
        return self.root / "track.csv"

    @property
    def html(self) -> Path:
        return self.root / "track.html"

    @property
    def trend_png(self) -> Path:
        return self.root / "trend.png"

    def change_map(self, index: int, label: str, suffix: str) -> Path:
        safe = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("._")[:60] or "scan"
        return self.root / "change_maps" / f"{index:02d}_{safe}{suffix}"


def map_limit_mm(track: Track) -> float:
    """The symmetric colour limit shared by every change map of the series: the largest
    99.9th percentile of |change| (a bump over 0.1 % of the ROI still shows its peak; a
    few stray vertices do not wash the maps out), at least 3 MDC, rounded up to 0.5 mm."""
    lim = 3.0 * track.options.mdc.surface_mm
    for r in track.results:
        if r.change_mm is not None and np.isfinite(r.change_mm).any():
            lim = max(lim, float(np.nanpercentile(np.abs(r.change_mm), 99.9)))
    return math.ceil(lim * 2.0) / 2.0


def _colours(values: np.ndarray, lim: float) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["coolwarm"]
    rgba = (np.asarray(cmap(np.clip(np.nan_to_num(values) / (2 * lim) + 0.5, 0, 1))) * 255).astype(np.uint8)
    rgba[~np.isfinite(values)] = (140, 140, 140, 255)
    return rgba


def write_change_map(track: Track, r: ScanResult, path: Path, lim: float) -> None:
    """The reference mesh coloured by ``r``'s change (blue = shrank, red = grew)."""
    assert r.change_mm is not None
    import trimesh

    mesh = track.reference.copy()
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_colours(r.change_mm, lim))
    mesh.vertex_attributes["change_mm"] = r.change_mm.astype(np.float64)
    write_mesh(mesh, path)


def change_map_png(track: Track, r: ScanResult, lim: float) -> bytes:
    from limbscan.validation.render import render_views

    assert r.change_mm is not None
    ref = track.results[track.reference_index].scan
    return render_views(track.reference, r.change_mm, track.frame,
                        f"{r.scan.label} ({r.scan.spec.date_text}) against {ref.label} "
                        f"({ref.spec.date_text}): + = grew", "change (mm)",
                        cmap="coolwarm", vmin=-lim, vmax=lim)


def trend_png(track: Track) -> bytes:
    """ROI volume and the perimeter change at each level against the date, with the
    reference's ±MDC band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dates = [r.scan.spec.date for r in track.results]
    mdc = track.options.mdc
    k = track.reference_index
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.0), dpi=110)
    vol = [r.figures.get("roi_volume_ml") for r in track.results]
    ok = [(d, v) for d, v in zip(dates, vol, strict=True) if v is not None]
    if ok:
        a1.plot([d for d, _ in ok], [v for _, v in ok], "o-", color="tab:blue", label="ROI volume")
    v0 = vol[k]
    if v0 is not None:
        band = v0 * mdc.volume_pct / 100.0
        a1.axhspan(v0 - band, v0 + band, color="tab:grey", alpha=0.25,
                   label=f"reference ± MDC ({mdc.volume_pct:g} %)")
    a1.set_ylabel("ROI volume (mL)")
    a1.set_title("ROI volume")
    a1.legend(fontsize=8)
    for name, h in track.levels:
        pct = [0.0 if i == k else getattr(r.vs_reference.get(f"perimeter_{name}_mm"), "pct", None)
               for i, r in enumerate(track.results)]
        pts = [(d, p) for d, p in zip(dates, pct, strict=True) if p is not None]
        if pts:
            a2.plot([d for d, _ in pts], [p for _, p in pts], "o-",
                    label=f"{name} ({track.distal_height_mm - h:.0f} mm from the distal end)")
    a2.axhspan(-mdc.perimeter_pct, mdc.perimeter_pct, color="tab:grey", alpha=0.25, label="± MDC")
    a2.axhline(0, color="black", lw=0.8)
    a2.set_ylabel("perimeter change vs reference (%)")
    a2.set_title("perimeters at fixed levels")
    a2.legend(fontsize=7)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def write_outputs(track: Track, folder: TrackFolder) -> dict[str, bytes]:
    """Write the JSON, the change maps (PLY + PNG) and the trend plot; returns the
    pictures by name for the page ("trend", and each scan's label)."""
    lim = map_limit_mm(track)
    pictures = {"trend": trend_png(track)}
    write_bytes(folder.trend_png, pictures["trend"])
    for i, r in enumerate(track.results, 1):
        if r.change_mm is None:
            continue
        write_change_map(track, r, folder.change_map(i, r.scan.label, ".ply"), lim)
        png = change_map_png(track, r, lim)
        write_bytes(folder.change_map(i, r.scan.label, ".png"), png)
        pictures[r.scan.label] = png
    doc = track_json(track)
    doc["change_map_limit_mm"] = lim
    write_json(folder.json, doc)
    return pictures


def change_viewers_html(track: Track) -> str:
    """Interactive 3D views of every scan's change map (the reference surface coloured by
    the change, the colour scale shared by the series), with the viewer library once."""
    from limbscan.viewer import colorbar_html, viewer_html, viewer_library_html

    lim = map_limit_mm(track)
    views = [viewer_html(track.reference, _colours(r.change_mm, lim), title=f"{r.scan.label} "
                         f"({r.scan.spec.date_text}): change vs the reference")
             for r in track.results if r.change_mm is not None]
    if not views:
        return ""
    return (viewer_library_html() + colorbar_html("coolwarm", -lim, lim, "change (mm): + = grew")
            + "".join(views))
