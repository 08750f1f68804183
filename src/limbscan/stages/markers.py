"""Stage C `markers`: the ArUco marker map that gives the scan its millimetres.

Reads the frames of stage A and their intrinsics, detects the markers of the base,
builds and jointly optimises the tag map and camera poses (:mod:`limbscan.aruco`)
and writes, in the marker frame (mm): ``map.json``, ``cameras.json``,
``report.json`` and a top view ``map.png``. Stage A's extra marker frames
(``frames.marker_frames``) join the optimisation; ``cameras.json`` and
``observations.json`` hold the selected frames only, the ones the later stages read.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbscan import aruco
from limbscan.config import MarkersConfig, PipelineConfig, from_dict
from limbscan.errors import ConfigError, StageError
from limbscan.fileio import read_json, write_bytes, write_json
from limbscan.inputs import CameraIntrinsics, ScanInput
from limbscan.logs import progress
from limbscan.scanfolder import ScanFolder

log = logging.getLogger(__name__)

STAGE = "markers"

# dictionaries tried (on a few frames) to suggest a fix when the configured one finds nothing
_SUGGEST = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000",
            "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


def load_frames_camera(scan: ScanFolder, scan_input: ScanInput) -> tuple[CameraIntrinsics, Path]:
    """Intrinsics of the frames: stage A's ``camera.json``, else the scan's camera.yaml."""
    path = scan.frames_camera
    if not path.is_file():
        return scan_input.camera, scan_input.camera_yaml
    try:
        data = read_json(path)
    except (OSError, ValueError) as exc:
        raise StageError(STAGE, f"cannot read intrinsics {path}: {exc}",
                         "rerun the frames stage (--from frames)") from exc
    try:
        return from_dict(CameraIntrinsics, data, str(path)), path
    except ConfigError as exc:
        raise StageError(STAGE, exc.message, "rerun the frames stage (--from frames)") from exc


def _suggest_dictionary(frames: list[Path], current: str) -> str | None:
    for name in _SUGGEST:
        if name == current:
            continue
        det = aruco.MarkerDetector(name)
        for path in frames[:: max(1, len(frames) // 5)][:5]:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is not None and len(det.detect(img).tags) >= 2:
                return name
    return None


def _fill_dilation(observations: dict[str, aruco.FrameObservations],
                   dilations: dict[str, float]) -> dict[str, Any]:
    """Give the frames whose own outline dilation could not be measured (markers too
    small or too oblique for the inner border edges) the scan's median: one camera,
    one tone curve, one print."""
    report: dict[str, Any] = {"frames_measured": len(dilations), "frames_given_median": 0,
                              "median_px": None}
    if not dilations:
        log.warning("the markers' outline dilation could not be measured in any frame "
                    "(markers too small); corners are left uncorrected")
        return report
    median = float(np.median(list(dilations.values())))
    report["median_px"] = round(median, 4)
    report["p10_p90_px"] = [round(float(v), 4) for v in np.percentile(list(dilations.values()), [10, 90])]
    for name, tags in observations.items():
        if tags and name not in dilations:
            observations[name] = aruco.remove_dilation(tags, median)
            report["frames_given_median"] += 1
    log.info("marker outline dilation %.3f px (median of %d frames; given to %d more)",
             median, len(dilations), report["frames_given_median"])
    return report


def map_markers(scan: ScanFolder, config: PipelineConfig, scan_input: ScanInput) -> dict[str, Any]:
    cfg = config.markers
    spec = scan_input.info.markers
    frames = scan.frame_paths()
    extra_frames = scan.marker_frame_paths()
    if not frames:
        raise StageError(STAGE, f"no frames in {scan.frames_dir}",
                         "run the frames stage first (--from frames)")
    camera, camera_path = load_frames_camera(scan, scan_input)
    K, dist = camera.K, camera.dist
    detector = aruco.MarkerDetector(spec.dictionary, cfg.marker_ids or None, cfg.min_marker_px,
                                    correct_dilation=cfg.correct_dilation, tone=cfg.image_tone,
                                    inner_edge=cfg.dilation_edge,
                                    dilation_per_tag=cfg.dilation_per_tag,
                                    common_level=cfg.common_level)

    observations: dict[str, aruco.FrameObservations] = {}
    sigmas: dict[str, dict[int, float]] = {}
    detection_rejects: dict[str, list[dict[str, Any]]] = {}
    dilations: dict[str, float] = {}
    for path in progress(frames + extra_frames, "detecting markers"):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise StageError(STAGE, f"cannot read frame {path}", "rerun the frames stage (--from frames)")
        h, w = img.shape
        if (w, h) != (camera.width, camera.height):
            raise StageError(STAGE, f"intrinsics in {camera_path} are for {camera.width}x{camera.height} "
                                    f"but frame {path.name} is {w}x{h}",
                             "give camera.yaml the width/height of the images it was calibrated on "
                             "(then rerun --from frames)")
        result = detector.detect(img, K, dist if camera.has_distortion else None)
        observations[path.name] = result.tags
        sigmas[path.name] = result.sigma
        if result.dilation_px is not None:
            dilations[path.name] = result.dilation_px
        if result.rejected:
            detection_rejects[path.name] = result.rejected
    dilation_report = _fill_dilation(observations, dilations) if cfg.correct_dilation else None
    selected = {p.name for p in frames}
    extra_names = {p.name for p in extra_frames} - selected
    extra_obs = {n: observations.pop(n) for n in extra_names}

    n_seen = sum(1 for t in observations.values() if t)
    if n_seen == 0:
        other = _suggest_dictionary(frames, spec.dictionary)
        hint = (f"the frames show {other} markers: set markers.dictionary: {other} in scan.yaml" if other
                else "check markers.dictionary in scan.yaml and that the base with its markers is in view")
        raise StageError(STAGE, f"no {spec.dictionary} markers found in any of the {len(frames)} frames "
                                f"in {scan.frames_dir}", hint)
    usable = {n: t for n, t in observations.items() if len(t) >= cfg.min_tags_per_frame}
    if len(usable) < cfg.min_frames:
        raise StageError(STAGE, f"markers ({spec.dictionary}) seen in only {len(usable)} of {len(frames)} "
                                f"frames, need at least {cfg.min_frames}",
                         "film so that the marker base stays in view, or lower markers.min_frames")
    groups = aruco.tag_groups(usable)
    if len(groups) > 1:
        desc = " and ".join(str(g) for g in groups[:3])
        raise StageError(STAGE, f"the marker map does not connect: tag groups {desc} are never seen "
                                "together in one frame",
                         "add views that show neighbouring tags of different groups together")

    ba_sigmas = sigmas
    if cfg.correct_dilation and dilations:
        # the frames given the scan's median dilation carry the least certain scale
        f = cfg.unmeasured_dilation_sigma_factor
        ba_sigmas = {n: (t if n in dilations else {i: v * f for i, v in t.items()})
                     for n, t in sigmas.items()}
    # the extra marker frames only sharpen the map: they join the solve, not the outputs
    solve_obs = {**usable, **{n: t for n, t in extra_obs.items() if len(t) >= cfg.min_tags_per_frame}}
    sol = aruco.solve_map(solve_obs, K, spec.size_mm, cfg.loss, cfg.loss_scale_px,
                          cfg.max_observation_rms_px, cfg.max_frame_rms_px, cfg.min_tag_frames,
                          ba_sigmas if cfg.weight_by_precision else None)
    full = sol.map
    m = aruco.MarkerMap(full.size_mm, full.tags, {n: T for n, T in full.cameras.items() if n in selected})
    if len(m.cameras) < cfg.min_frames:
        raise StageError(STAGE, f"only {len(m.cameras)} of {len(frames)} frames fit the marker map "
                                f"(need {cfg.min_frames}); overall RMS {sol.residuals.overall_rms():.2f} px",
                         "check camera.yaml (intrinsics of this camera) and markers.size_mm; "
                         "reject reasons are in the log")

    free_sides = aruco.free_side_lengths(full, solve_obs, K)
    write_json(scan.marker_map, map_json(m))
    write_json(scan.marker_cameras, cameras_json(m, sol, usable, sigmas))
    write_json(scan.marker_observations, observations_json(m, sol, usable, sigmas))
    report = build_report(m, sol, frames, observations, detection_rejects, free_sides, spec.dictionary,
                          str(camera_path))
    report["marker_frames"] = {"found": len(extra_names),
                               "used": sum(1 for n in full.cameras if n in extra_names)}
    report["outline_dilation"] = dilation_report
    report["outline_dilation_per_frame_px"] = {n: round(v, 4) for n, v in sorted(dilations.items())}
    report["warnings"] = quality_warnings(report, cfg)
    for w in report["warnings"]:
        log.warning("%s", w)
    write_json(scan.markers_report, report)
    write_bytes(scan.markers_plot, plot_map(m))
    log.info("marker map: %d tags, %d/%d frames (and %d/%d marker frames), RMS %.3f px, "
             "planarity %.3f mm", len(m.tags), len(m.cameras), len(frames),
             report["marker_frames"]["used"], len(extra_names), report["overall_rms_px"],
             report["planarity_rms_mm"])
    return {"tags": len(m.tags), "frames_used": len(m.cameras), "frames": len(frames),
            "marker_frames_used": report["marker_frames"]["used"],
            "rms_px": round(report["overall_rms_px"], 4),
            "side_spread_percent": report["scale_consistency"]["relative_spread_percent"]}


def map_json(m: aruco.MarkerMap) -> dict[str, Any]:
    return {"size_mm": m.size_mm,
            "markers": {str(i): {"corners_mm": m.tag_corners(i).round(5).tolist(),
                                 "R": m.tags[i][:3, :3].round(9).tolist(),
                                 "t": m.tags[i][:3, 3].round(5).tolist()} for i in sorted(m.tags)}}


def cameras_json(m: aruco.MarkerMap, sol: aruco.MapSolution,
                 observations: dict[str, aruco.FrameObservations],
                 sigmas: dict[str, dict[int, float]]) -> dict[str, Any]:
    frames = {}
    for name in sorted(m.cameras):
        T = m.cameras[name]
        frames[name] = {"R": T[:3, :3].round(9).tolist(), "t": T[:3, 3].round(5).tolist(),
                        "n_tags": sum(1 for i in observations[name] if i in m.tags
                                      and (name, i) in sol.residuals.per_observation),
                        "rms_px": round(sol.residuals.frame_rms(name), 4),
                        "edge_sigma_px": round(float(np.median([sigmas[name][i] for i in observations[name]
                                                                if i in sigmas.get(name, {})] or [0.0])), 4)}
    return {"frames": frames}


def observations_json(m: aruco.MarkerMap, sol: aruco.MapSolution,
                      observations: dict[str, aruco.FrameObservations],
                      sigmas: dict[str, dict[int, float]]) -> dict[str, Any]:
    """The corner observations the map was solved from (pinhole pixels of the frames' K,
    OpenCV convention, outline dilation removed), per posed frame and tag, with the
    corners' standard error: stage D adds them to its bundle adjustment."""
    frames: dict[str, Any] = {}
    for name in sorted(m.cameras):
        tags = {str(i): {"corners_px": np.asarray(c, np.float64).round(4).tolist(),
                         "sigma_px": round(float(sigmas.get(name, {}).get(i, 0.0)), 4)}
                for i, c in sorted(observations[name].items())
                if i in m.tags and (name, i) in sol.residuals.per_observation}
        if tags:
            frames[name] = tags
    return {"frames": frames}


def build_report(m: aruco.MarkerMap, sol: aruco.MapSolution, frames: list[Path],
                 observations: dict[str, aruco.FrameObservations],
                 detection_rejects: dict[str, list[dict[str, Any]]], free_sides: dict[int, float],
                 dictionary: str, camera_source: str) -> dict[str, Any]:
    res = sol.residuals
    frame_rms = {n: res.frame_rms(n) for n in m.cameras}
    corners = np.concatenate([m.tag_corners(i) for i in sorted(m.tags)])
    sides = np.array(list(free_sides.values()))
    rejected = {}
    for p in frames:
        if not observations.get(p.name):
            rej = detection_rejects.get(p.name, [])
            rejected[p.name] = (f"all {len(rej)} detections rejected: "
                                f"{'; '.join(sorted({r['reason'] for r in rej}))}" if rej
                                else "no markers detected")
    rejected.update({n: r for n, r in sol.rejected_frames.items()
                     if n not in m.cameras and n in observations})
    for n in observations:
        if observations[n] and n not in m.cameras and n not in rejected:
            rejected[n] = "too few tags"
    return {
        "dictionary": dictionary,
        "size_mm": m.size_mm,
        "intrinsics": camera_source,
        "frames": len(frames),
        "frames_used": len(m.cameras),
        "frames_rejected": dict(sorted(rejected.items())),
        "tags_found": sorted({i for t in observations.values() for i in t}),
        "tags_mapped": sorted(m.tags),
        "tags_dropped": {str(i): r for i, r in sorted(sol.dropped_tags.items())},
        "detections_rejected": detection_rejects,
        "observations_dropped": [{"frame": n, "tag": i, "rms_px": round(e, 3)}
                                 for n, i, e in sol.dropped_observations],
        "overall_rms_px": res.overall_rms(),
        "frame_rms_px": {"median": float(np.median(list(frame_rms.values()))),
                         "max": float(max(frame_rms.values())),
                         "per_frame": {n: round(e, 4) for n, e in sorted(frame_rms.items())}},
        "tags": {str(i): {"observations": sum(1 for (_, j) in res.per_observation if j == i),
                          "rms_px": round(res.tag_rms(i), 4),
                          "free_side_mm": round(free_sides[i], 4) if i in free_sides else None}
                 for i in sorted(m.tags)},
        "planarity_rms_mm": float(np.sqrt(np.mean(corners[:, 2] ** 2))),
        "planarity_max_mm": float(np.max(np.abs(corners[:, 2]))),
        "scale_consistency": {
            "description": "side lengths of the tags re-triangulated freely from the optimised cameras",
            "tags": len(sides),
            "mean_side_mm": float(sides.mean()) if len(sides) else None,
            "std_side_mm": float(sides.std()) if len(sides) else None,
            "relative_spread_percent": float(100 * sides.std() / sides.mean()) if len(sides) else None,
            "mean_error_percent": float(100 * (sides.mean() / m.size_mm - 1)) if len(sides) else None,
        },
    }


def quality_warnings(report: dict[str, Any], cfg: MarkersConfig) -> list[str]:
    """What in a solved map says its scale cannot be trusted to the usual 0.05 %."""
    out = []
    spread = report["scale_consistency"]["relative_spread_percent"]
    per_frame = report["frame_rms_px"]["per_frame"]
    worst = max(per_frame, key=per_frame.get) if per_frame else None
    over = [n for n, e in per_frame.items() if e > cfg.warn_frame_rms_px]
    if spread is not None and spread > cfg.warn_side_spread_percent:
        out.append(f"the markers' corners disagree: their sides re-triangulated freely spread by "
                   f"{spread:.2f} % (over {cfg.warn_side_spread_percent} %), so the scale is uncertain by "
                   "about as much; markers blurred, too small in the image or not flat: refocus on the "
                   "base, film closer or print larger markers")
    if worst is not None and over:
        out.append(f"{len(over)} frame(s) fit the marker map worse than {cfg.warn_frame_rms_px} px "
                   f"(worst {per_frame[worst]:.2f} px, {worst}): blurred or moving markers, or "
                   "intrinsics that do not fit this camera (check camera.yaml)")
    return out


def plot_map(m: aruco.MarkerMap) -> bytes:
    """Top view (PNG bytes) of the tags and camera centres in the marker frame."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    for i in sorted(m.tags):
        c = m.tag_corners(i)
        ax.fill(c[:, 0], c[:, 1], color="0.2", alpha=0.8)
        ax.plot(c[[0, 1], 0], c[[0, 1], 1], color="tab:red", lw=1.5)
        ctr = c.mean(axis=0)
        ax.annotate(str(i), ctr[:2], color="tab:orange", ha="center", va="center", fontsize=8)
    if m.cameras:
        C = np.stack([m.camera_centre(n) for n in sorted(m.cameras)])
        sc = ax.scatter(C[:, 0], C[:, 1], c=C[:, 2], s=12, cmap="viridis")
        fig.colorbar(sc, ax=ax, shrink=0.7, label="camera height z (mm)")
    ax.plot([0], [0], "k+")
    ax.annotate("", (25, 0), (0, 0), arrowprops={"arrowstyle": "->", "color": "tab:red"})
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"marker map: {len(m.tags)} tags, {len(m.cameras)} cameras (top view)")
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
