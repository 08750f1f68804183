"""The check's section: the figures of :mod:`~limbscan.check.analyse`, a verdict (OK or
RETAKE, with the reasons) and concrete advice for the next take."""

from __future__ import annotations

from typing import Any

import numpy as np

from .analyse import (
    blur_figures,
    coverage_figures,
    exposure_figures,
    runs,
    span,
    timecode,
)
from .capture import Capture, View
from .limits import BAND_WORDS, MAX_EDGE_BLUR_PX, CheckLimits

OK = "OK"
RETAKE = "RETAKE"


def _when(v: View) -> str:
    return timecode(v.time_s) if v.time_s is not None else v.name


def _in_sector(az: float, start: float, width: float) -> bool:
    return bool((az - start) % 360.0 <= width)


def _sector(start: float, end: float) -> str:
    return f"azimuth {round(start / 5) * 5 % 360:.0f}-{round(end / 5) * 5 % 360:.0f} deg"


def markers_figures(cap: Capture) -> dict[str, Any]:
    """Marker visibility in the sharp marker frames (blurred ones are the blur's figures)."""
    views = [v for v in cap.views if not v.blurred]
    posed = np.array([v.posed for v in views], bool)
    pos = {int(i): k for k, i in enumerate(cap.series.index.tolist())}
    hidden = []
    for a, b in runs(~posed):
        pa, pb = pos.get(views[a].index), pos.get(views[b].index)
        if pa is not None and pb is not None:
            hidden.append(span(cap, pa, pb))
    return {"frames_checked": len(cap.views), "sharp_frames_checked": len(views),
            "posed": int(posed.sum()),
            "posed_fraction": round(float(posed.mean()), 4) if len(views) else 0.0,
            "tags_per_frame_median": (float(np.median([v.n_tags for v in views]))
                                      if views else 0.0),
            "tags_mapped": cap.tags_mapped, "hidden_runs": hidden}


def distance_figures(cap: Capture, usable: list[View]) -> dict[str, Any]:
    d = np.array([v.distance_mm for v in usable])
    sides = [f.side_px for f in cap.marker_frames if f.side_px]
    out: dict[str, Any] = {"marker_side_px_median": (round(float(np.median(sides)), 1)
                                                     if sides else None)}
    if len(d):
        out.update(min_mm=round(float(d.min()), 1), median_mm=round(float(np.median(d)), 1),
                   max_mm=round(float(d.max()), 1),
                   mm_per_px_median=round(float(np.median(d)) / cap.fx_analysis, 3))
    return out


Findings = tuple[list[str], list[str]]
"""Reasons to retake, and advice."""


def _marker_findings(markers: dict[str, Any], posed: list[View], blur_blamed: bool,
                     limits: CheckLimits) -> Findings:
    reasons: list[str] = []
    advice: list[str] = []
    if not posed:
        if blur_blamed:
            reasons.append("no camera could be posed from the markers: they are too blurred "
                           "to read")
        else:
            reasons.append("no camera could be posed from the markers: the marker base is not "
                           "in view, or scan.yaml names the wrong markers.dictionary")
            advice.append("keep the whole marker base in view, and check markers.dictionary "
                          "and markers.size_mm in scan.yaml")
    elif markers["posed_fraction"] < limits.min_usable_fraction:
        hidden = 1.0 - markers["posed_fraction"]
        reasons.append(f"markers hidden or unreadable in {hidden:.0%} of the sharp frames "
                       f"(the run needs {limits.min_usable_fraction:.0%} of its frames "
                       "posed: sfm.min_registered_fraction)")
        longest = sorted(markers["hidden_runs"], key=lambda r: -(r.get("to_s", 0.0)
                                                                 - r.get("from_s", 0.0)))
        when = ", ".join(r["text"] for r in longest[:3])
        if not blur_blamed:   # else the blur's advice is the one to follow
            advice.append(f"keep the marker base in view{f' ({when})' if when else ''}: do "
                          "not cover it with a hand or cut it off at the image border")
    return reasons, advice


def _coverage_findings(cover: dict[str, Any], cover_posed: dict[str, Any], posed: list[View],
                       usable: list[View], limits: CheckLimits, bands: bool = True) -> Findings:
    """The pooled azimuth gap (a reason when wider than the pair angle) and, with ``bands``,
    advice for the elevation bands' own gaps (not for a work folder: there the views are
    the frames stage A kept, sparse by design)."""
    reasons: list[str] = []
    advice: list[str] = []
    pair = limits.pair_angle_deg
    if not usable:
        return reasons, advice          # the markers' or the blur's findings say why
    g0, g1 = cover["gap_deg"]
    width = cover["max_gap_deg"]
    side = _sector(g0, g1)
    if width > pair:
        blurred_inside = [v for v in posed if v.blurred and _in_sector(v.azimuth_deg, g0, width)]
        if cover_posed["max_gap_deg"] <= pair and blurred_inside:
            times = sorted({_when(v) for v in blurred_inside})
            reasons.append(f"the views from {side} are all blurred: the widest azimuth gap of "
                           f"sharp views is {width:.0f} deg, over the dense stage's "
                           f"{pair:g} deg pair angle (dense.pair_angle_max_deg)")
            advice.append(f"hold still / move slower there ({', '.join(times[:3])}"
                          f"{' ...' if len(times) > 3 else ''}), or film {side} again")
        else:
            edges = [min(usable, key=lambda v: abs((v.azimuth_deg - g + 180) % 360 - 180))
                     for g in (g0, g1)]
            when = " and ".join(dict.fromkeys(_when(v) for v in edges))
            reasons.append(f"no sharp view from {side}: a {width:.0f} deg gap, over the dense "
                           f"stage's {pair:g} deg pair angle (dense.pair_angle_max_deg)")
            advice.append(f"film the side at {side} (you were at its edges at {when}): walk "
                          "all the way around the limb on every ring")
    if len(usable) < 3 or not bands:
        return reasons, advice
    for band in cover["bands"]:
        if band["views"] == 0:
            advice.append(f"no views {BAND_WORDS[band['band']]}: add a ring there")
            continue
        b0, b1 = band["gap_deg"]
        inside_main = width > pair and _in_sector((b0 + band["max_gap_deg"] / 2) % 360, g0, width)
        if band["max_gap_deg"] > 180.0:
            advice.append(f"film all the way round {BAND_WORDS[band['band']]}")
        elif band["max_gap_deg"] > pair and not inside_main:
            advice.append(f"film {_sector(b0, b1)} {BAND_WORDS[band['band']]}")
    return reasons, advice


def _blur_findings(blur: dict[str, Any], limits: CheckLimits) -> Findings:
    reasons: list[str] = []
    advice: list[str] = []
    limit_frac = 1.0 - limits.min_usable_fraction
    if blur["defocused_fraction"] is not None and blur["defocused_fraction"] > limit_frac:
        reasons.append(f"the markers are out of focus or smeared in "
                       f"{blur['defocused_fraction']:.0%} of the checked frames (edge blur "
                       f"{blur['median_edge_blur_px']:.1f} px, over {MAX_EDGE_BLUR_PX:g} px: "
                       "the marker scale degrades, docs/stages/markers.md)")
        advice.append("let the phone focus on the base (tap it on the screen), use more light, "
                      "move slower; or film closer / print larger markers")
    if blur["blurred_fraction"] > limit_frac:
        reasons.append(f"{blur['blurred_fraction']:.0%} of the capture has no sharp frame "
                       f"(stage A keeps one per slot of {limits.target_frames}, "
                       "frames.target_frames; the run needs "
                       f"{limits.min_usable_fraction:.0%} registered, sfm.min_registered_fraction)")
    long_runs = [r for r in blur["blurred_runs"] if "from_s" not in r
                 or r["to_s"] - r["from_s"] >= 1.0]
    if long_runs:
        advice.append("hold still " + ("between " if "from_s" in long_runs[0] else "for ")
                      + ", ".join(r["text"] for r in long_runs[:4])
                      + (" ..." if len(long_runs) > 4 else "") + " (blurred)")
    return reasons, advice


def _exposure_findings(exposure: dict[str, Any], limits: CheckLimits) -> Findings:
    reasons: list[str] = []
    advice: list[str] = []
    if exposure["bad_fraction"] > 1.0 - limits.min_usable_fraction:
        reasons.append(f"{exposure['bad_fraction']:.0%} of the frames are badly exposed "
                       f"(overexposed {exposure['overexposed_fraction']:.0%}, too dark "
                       f"{exposure['dark_fraction']:.0%})")
    if exposure["bad_runs"]:
        r = exposure["bad_runs"][0]
        more = " ..." if len(exposure["bad_runs"]) > 1 else ""
        advice.append(f"{r['problem']} {r['text']}{more}: even, diffuse light; no window or lamp "
                      "behind the limb; lock the exposure on the skin")
    return reasons, advice


def _distance_findings(distance: dict[str, Any], limits: CheckLimits) -> Findings:
    advice: list[str] = []
    side = distance.get("marker_side_px_median")
    if side is not None and side < 2 * limits.min_marker_px:
        advice.append(f"film closer: the markers are only {side:.0f} px across (the marker "
                      f"stage rejects those under {limits.min_marker_px:g} px, "
                      "markers.min_marker_px)")
    if "min_mm" in distance and distance["max_mm"] > 2.0 * distance["min_mm"]:
        advice.append(f"keep about the same distance all the way round (it ranged "
                      f"{distance['min_mm']:.0f}-{distance['max_mm']:.0f} mm)")
    return [], advice


def assess(cap: Capture, limits: CheckLimits) -> dict[str, Any]:
    """The check's section (JSON-ready) of one capture."""
    blur, sharp, env = blur_figures(cap, limits)
    exposure, _ = exposure_figures(cap, limits)
    pos = {int(i): k for k, i in enumerate(cap.series.index.tolist())}
    for v in cap.views:
        v.blurred = not bool(sharp[pos[v.index]]) if v.index in pos else False
    posed = [v for v in cap.views if v.posed]
    usable = [v for v in posed if not v.blurred]
    cover = coverage_figures(usable)
    cover_posed = coverage_figures(posed)
    markers = markers_figures(cap)
    distance = distance_figures(cap, usable)
    limit_frac = 1.0 - limits.min_usable_fraction
    blur_blamed = ((blur["defocused_fraction"] or 0.0) > limit_frac
                   or blur["blurred_fraction"] > limit_frac)
    reasons: list[str] = []
    advice: list[str] = []
    for r, a in (_marker_findings(markers, posed, blur_blamed, limits),
                 _coverage_findings(cover, cover_posed, posed, usable, limits,
                                    bands=cap.origin == "scan folder"),
                 _blur_findings(blur, limits), _exposure_findings(exposure, limits),
                 _distance_findings(distance, limits)):
        reasons += r
        advice += a
    return {
        "verdict": RETAKE if reasons else OK,
        "reasons": reasons,
        "advice": advice,
        "origin": cap.origin,
        "source": {"kind": cap.kind, "media": cap.source, "frames": len(cap.series.index),
                   "fps": cap.fps or None, "duration_s": round(cap.duration_s, 2) or None,
                   "decoded": cap.decoded if cap.kind == "video" else "all photos",
                   "step_s": round(cap.step_s, 3) if cap.kind == "video" else None,
                   "size": list(cap.size), "analysis_size": list(cap.analysis_size)},
        "coverage": cover,
        "coverage_all_posed": {k: cover_posed[k] for k in ("views", "max_gap_deg", "gap_deg")},
        "blur": blur,
        "exposure": exposure,
        "markers": markers,
        "distance": distance,
        "limits": limits.describe(),
        "series": _series(cap, env),
        "views": [_view(v) for v in cap.views],
    }


def _r(x: float, nd: int) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _series(cap: Capture, env: np.ndarray) -> dict[str, Any]:
    s = cap.series
    out: dict[str, Any] = {
        "index": s.index.astype(int).tolist(),
        "sharpness": [_r(v, 2) for v in s.sharpness],
        "steady_sharpness": [_r(v, 2) for v in env],
        "mean_grey": [_r(v, 1) for v in s.mean],
        "clipped": [_r(v, 4) for v in s.clipped],
    }
    if s.time_s is not None:
        out["time_s"] = [round(float(t), 3) for t in s.time_s]
    else:
        out["names"] = list(s.names)
    return out


def _view(v: View) -> dict[str, Any]:
    return {"index": v.index, "time_s": None if v.time_s is None else round(v.time_s, 3),
            "name": v.name, "tags": v.n_tags, "posed": v.posed, "blurred": v.blurred,
            "azimuth_deg": _r(v.azimuth_deg, 1), "elevation_deg": _r(v.elevation_deg, 1),
            "distance_mm": _r(v.distance_mm, 1)}


def summary_lines(section: dict[str, Any]) -> list[str]:
    """A short text summary of a section (the CLI prints it)."""
    c, b, e, m, d = (section[k] for k in ("coverage", "blur", "exposure", "markers", "distance"))
    pair = section["limits"]["max_azimuth_gap_deg"]["value"]
    el = c["elevation_range_deg"]
    lines = [f"verdict: {section['verdict']}",
             f"coverage: widest azimuth gap {c['max_gap_deg']:.0f} deg (limit {pair:g}, "
             f"dense.pair_angle_max_deg) over {c['views']} sharp posed views"
             + (f", elevation {el[0]:.0f}-{el[1]:.0f} deg" if el else ""),
             f"blur: {b['blurred_fraction']:.0%} of the capture without a sharp frame"
             + (f", marker edge blur {b['median_edge_blur_px']:.2f} px (limit "
                f"{section['limits']['max_edge_blur_px']['value']:g})"
                if b["median_edge_blur_px"] is not None else ""),
             f"exposure: {e['bad_fraction']:.0%} of the frames badly exposed"
             + (f", median grey {e['mean_grey_median']:.0f}" if e["mean_grey_median"] is not None
                else ""),
             f"markers: posed in {m['posed_fraction']:.0%} of {m['sharp_frames_checked']} sharp "
             f"checked frames, {m['tags_mapped']} tags mapped"]
    if "min_mm" in d:
        lines.append(f"distance: {d['min_mm']:.0f}-{d['max_mm']:.0f} mm from the base centre "
                     f"(median {d['median_mm']:.0f}, {d['mm_per_px_median']:.2f} mm/px at the "
                     "dense stage's size)")
    lines += [f"reason: {r}" for r in section["reasons"]]
    lines += [f"advice: {a}" for a in section["advice"]]
    return lines
