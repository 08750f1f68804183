"""The check's picture (PNG bytes) from its section: the coverage of view directions seen from
above (a polar azimuth x elevation histogram with every view, the widest gap shaded) beside
blur, exposure and marker visibility over the capture."""

from __future__ import annotations

import io
from typing import Any

import numpy as np


def _polar(ax: Any, section: dict[str, Any]) -> None:
    cov = section["coverage"]
    hist = np.asarray(cov["histogram"], float)
    az_edges = np.radians(np.arange(0.0, 360.0 + 1e-9, cov["azimuth_bin_deg"]))
    r_edges = 90.0 - np.arange(0.0, 90.0 + 1e-9, cov["elevation_bin_deg"])  # 0 = overhead
    if hist.size and hist.max() > 0:
        mesh = ax.pcolormesh(az_edges, r_edges, np.ma.masked_equal(hist, 0), cmap="Blues",
                             vmin=0, shading="flat")
        ax.figure.colorbar(mesh, ax=ax, shrink=0.6, pad=0.1, label="sharp posed views per bin")
    views = [v for v in section["views"] if v["posed"]]
    sharp = [v for v in views if not v["blurred"]]
    blurred = [v for v in views if v["blurred"]]
    if sharp:
        ax.scatter(np.radians([v["azimuth_deg"] for v in sharp]),
                   [90.0 - v["elevation_deg"] for v in sharp], s=6, c="tab:green",
                   label="sharp view")
    if blurred:
        ax.scatter(np.radians([v["azimuth_deg"] for v in blurred]),
                   [90.0 - v["elevation_deg"] for v in blurred], s=12, c="tab:red", marker="x",
                   label="blurred view")
    limit = section["limits"]["max_azimuth_gap_deg"]["value"]
    if cov["views"] and cov["max_gap_deg"] > limit:
        g0, _ = cov["gap_deg"]
        theta = np.radians(np.linspace(g0, g0 + cov["max_gap_deg"], 60))
        ax.fill_between(theta, 0, 90, color="tab:red", alpha=0.15,
                        label=f"gap {cov['max_gap_deg']:.0f} deg (limit {limit:g})")
    ax.set_theta_zero_location("E")
    ax.set_theta_direction(1)
    ax.set_ylim(0, 90)
    ax.set_yticks([30, 60, 90])
    ax.set_yticklabels(["60", "30", "0"], fontsize=7)
    ax.set_title("views seen from above (azimuth from marker 0; radius: elevation)", fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", bbox_to_anchor=(-0.25, -0.22), fontsize=7)


def _runs(ax: Any, spans: list[dict[str, Any]], color: str) -> None:
    for r in spans:
        if "from_s" in r:
            ax.axvspan(r["from_s"], r["to_s"], color=color, alpha=0.2, lw=0)


def plot_check(section: dict[str, Any]) -> bytes:
    """The check's picture (PNG bytes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 6), dpi=90)
    grid = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.35], hspace=0.45)
    _polar(fig.add_subplot(grid[:, 0], projection="polar"), section)
    series = section["series"]
    x = np.asarray(series.get("time_s", range(len(series["index"]))), float)
    xlabel = "time (s)" if "time_s" in series else "photo"
    s = np.asarray([np.nan if v is None else v for v in series["sharpness"]], float)
    env = np.asarray([np.nan if v is None else v for v in series["steady_sharpness"]], float)
    ratio = section["limits"]["sharp_ratio"]["value"]
    ax = fig.add_subplot(grid[0, 1])
    ax.plot(x, s / np.where(env > 0, env, np.nan), lw=0.6, color="0.3")
    ax.axhline(ratio, color="tab:orange", lw=0.8, label=f"blurred below {ratio:g}")
    _runs(ax, section["blur"]["blurred_runs"], "tab:red")
    ax.set_ylabel("sharpness /\nsteady", fontsize=8)
    ax.set_ylim(0, 1.6)
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(f"verdict: {section['verdict']}", fontsize=10, loc="left",
                 color="tab:green" if section["verdict"] == "OK" else "tab:red")
    ax = fig.add_subplot(grid[1, 1], sharex=ax)
    mean = np.asarray([np.nan if v is None else v for v in series["mean_grey"]], float)
    clipped = np.asarray([np.nan if v is None else v for v in series["clipped"]], float)
    ax.plot(x, mean, lw=0.8, color="0.3", label="mean grey")
    ax.set_ylim(0, 255)
    ax.set_ylabel("mean grey", fontsize=8)
    twin = ax.twinx()
    twin.plot(x, 100 * clipped, lw=0.8, color="tab:orange", label="% clipped")
    twin.set_ylabel("% clipped", fontsize=8)
    _runs(ax, section["exposure"]["bad_runs"], "tab:red")
    ax = fig.add_subplot(grid[2, 1], sharex=ax)
    views = section["views"]
    vx = [v["time_s"] if v["time_s"] is not None else k for k, v in enumerate(views)]
    ax.scatter(vx, [v["tags"] for v in views], s=5,
               c=["tab:green" if v["posed"] else "tab:red" for v in views])
    _runs(ax, section["markers"]["hidden_runs"], "tab:red")
    ax.set_ylabel("tags seen\n(red: no pose)", fontsize=8)
    ax.set_xlabel(xlabel)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
