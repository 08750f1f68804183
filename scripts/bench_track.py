"""Benchmark ``limbscan track`` on series made from phantoms' exact ground-truth meshes.

For each phantom: the reference (the phantom), the same surface tessellated otherwise (0 %),
the same with smooth reconstruction-like noise (0 %), distal radial growth of +1 % and
+3 % of the ROI volume (the proximal part unchanged), a 2 mm bulge, and a uniform +3 %
radial growth moved on the base (4°, 3.6 mm): tracked with the default in-plane
alignment. A second series moves the +3 % and the bulge scans by a 3° tilt and a
3.5 mm shift and is tracked with ``--align full``; a third shows the known limit, a
uniform growth under ``--align full``. The true changes are the constructed ones
(checked with the exact ROI cut); every scan's reported change, verdict, alignment and
the bulge's location error go to ``bench/track.json``, with the times.

Usage: python scripts/bench_track.py [--phantoms tt-conical tf-aqua] [--out bench]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy import sparse

from limbscan.commands.track import csv_text
from limbscan.fileio import write_json, write_text
from limbscan.inputs import RoiSpec
from limbscan.measure.roi import cut_roi
from limbscan.meshio import write_mesh
from limbscan.synth.phantoms import get_phantom
from limbscan.track import synthetic as syn
from limbscan.track.analysis import TrackOptions, summary_rows, track_series
from limbscan.track.mdc import sock_ply
from limbscan.track.outputs import TrackFolder, write_outputs
from limbscan.track.page import track_html
from limbscan.track.series import load_series

CUT_FRACTION = 0.15
"""The ROI: above 15 % of the phantom's height."""
STABLE_FRACTION = 0.46
"""The profiled growth leaves the phantom unchanged below this fraction of its height."""


def smooth_noise(mesh: trimesh.Trimesh, sigma_mm: float, seed: int) -> trimesh.Trimesh:
    """Spatially smooth noise along the normals (like a reconstruction's), SD ``sigma_mm``."""
    noise = np.random.default_rng(seed).normal(0.0, 1.0, len(mesh.vertices))
    e = mesh.edges_unique
    n = len(mesh.vertices)
    adj = sparse.coo_matrix((np.ones(2 * len(e)), (e.ravel(), e[:, ::-1].ravel())), shape=(n, n)).tocsr()
    adj = sparse.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    for _ in range(30):
        noise = 0.5 * noise + 0.5 * (adj @ noise)
    noise *= sigma_mm / noise.std()
    return trimesh.Trimesh(mesh.vertices + mesh.vertex_normals * noise[:, None], mesh.faces, process=False)


def build(phantom: str, folder: Path) -> dict[str, Any]:
    ph = get_phantom(phantom)
    ref = ph.mesh
    assert ph.shape is not None
    height = float(ref.vertices[:, 2].max())
    cut = round(CUT_FRACTION * height)
    stable = STABLE_FRACTION * height

    def roi_volume(m: trimesh.Trimesh) -> float:
        return float(cut_roi(m, RoiSpec(height_mm=cut)).volume)

    v_roi = roi_volume(ref)
    grow3 = syn.grow_by_volume(ref, 3.0, stable, v_roi)[0]
    bulge, centre = syn.add_bulge(ref, 0.67 * height, 45.0, 2.0)
    uniform = syn.grow_by_volume(ref, 3.0, None)[0]
    tilt: tuple[float, tuple[float, float, float], tuple[float, float, float]] = (
        3.0, (1.0, 0.5, 0.2), (2.0, -1.5, 2.5))
    scans = {  # name: (mesh as written, the same unmoved (for the truth))
        "ref": (ref, ref),
        "same": (ph.shape.mesh(n_phi=200, dz_mm=1.2, n_cap=50),) * 2,
        "noise": (smooth_noise(ref, 0.1, 0),) * 2,
        "grow1": (syn.grow_by_volume(ref, 1.0, stable, v_roi)[0],) * 2,
        "grow3": (grow3, grow3),
        "bulge": (bulge, bulge),
        "uniform3_moved": (syn.rigid_motion(uniform, 4.0, (0, 0, 1), (3.0, -2.0, 0.0)), uniform),
        "grow3_tilted": (syn.rigid_motion(grow3, *tilt), grow3),
        "bulge_tilted": (syn.rigid_motion(bulge, *tilt), bulge),
        "uniform3": (uniform, uniform),
    }
    truth = {}
    for name, (m, unmoved) in scans.items():
        write_mesh(m, folder / f"{name}.ply")
        truth[name] = 100.0 * (roi_volume(unmoved) - v_roi) / v_roi
    return {"cut_mm": cut, "stable_mm": stable, "truth": truth, "bulge_centre": centre,
            "vertices": len(ref.vertices), "roi_volume_ml": v_roi / 1000.0}


def run_series(folder: Path, names: list[str], options: TrackOptions, built: dict[str, Any],
               out: Path) -> dict[str, Any]:
    t0, c0 = time.perf_counter(), time.process_time()
    scans = load_series([f"{folder / n}.ply@2026-01-{i + 1:02d}" for i, n in enumerate(names)])
    track = track_series(scans, options)
    t_track = time.perf_counter() - t0
    tf = TrackFolder(out)
    pictures = write_outputs(track, tf)
    write_text(tf.csv, csv_text(summary_rows(track)))
    write_text(tf.html, track_html(track, pictures))
    rows = []
    for r in track.results[1:]:
        name = r.scan.label
        c = r.vs_reference["roi_volume_ml"]
        true = built["truth"][name]
        row = {"scan": name, "true_change_pct": true, "reported_change_pct": c.pct,
               "error_pp": None if c.pct is None else c.pct - true, "verdict": c.verdict,
               "sock_ply": sock_ply(c.pct),
               "alignment": r.registration.coarse, "align_fitness": r.registration.fitness,
               "align_rmse_mm": r.registration.inlier_rmse_mm,
               "map_p05_mm": r.map_stats.get("p05_mm"), "map_p95_mm": r.map_stats.get("p95_mm"),
               "map_peak_mm": r.map_stats.get("peak_mm"), "warnings": r.warnings}
        if name.startswith("bulge"):
            row["bulge_location_error_mm"] = float(np.linalg.norm(
                np.asarray(r.map_stats["peak_at_mm"]) - built["bulge_centre"]))
        rows.append(row)
    return {"alignment": track.align, "scans": rows, "seconds_track": round(t_track, 2),
            "seconds_with_outputs": round(time.perf_counter() - t0, 2),
            "cpu_seconds_with_outputs": round(time.process_time() - c0, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", nargs="+", default=["tt-conical", "tf-aqua"])
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    load = os.getloadavg()[0]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-track-") as tmp:
        for phantom in args.phantoms:
            folder = Path(tmp) / phantom
            folder.mkdir()
            built = build(phantom, folder)
            roi = RoiSpec(height_mm=built["cut_mm"])
            series = {
                "plane": (["ref", "same", "noise", "grow1", "grow3", "bulge", "uniform3_moved"],
                          TrackOptions(roi=roi)),
                "full": (["ref", "grow3_tilted", "bulge_tilted"], TrackOptions(roi=roi, align="full")),
                "full_uniform_limit": (["ref", "uniform3"], TrackOptions(roi=roi, align="full")),
            }
            results[phantom] = {
                "vertices": built["vertices"], "roi_cut_mm": built["cut_mm"],
                "roi_volume_ml": built["roi_volume_ml"], "growth_stable_below_mm": built["stable_mm"],
                "bulge_centre_mm": built["bulge_centre"].tolist(),
                **{k: run_series(folder, names, opts, built, Path(tmp) / f"out-{phantom}-{k}")
                   for k, (names, opts) in series.items()}}
            print(phantom, {k: [(s["scan"], round(s["error_pp"], 4)) for s in v["scans"]]
                            for k, v in results[phantom].items() if isinstance(v, dict) and "scans" in v})
    worst = max(abs(s["error_pp"]) for r in results.values() for k in ("plane", "full")
                for s in r[k]["scans"])
    doc = {
        "benchmark": "limbscan track on phantom series with known ROI volume changes",
        "target": "reported volume change within 0.2 percentage points of the truth; the bulge "
                  "within 10 mm; 0 % pairs within measurement error",
        "worst_error_pp_plane_and_full": worst,
        "meets_target": bool(worst <= 0.2),
        "phantoms": results,
        "load_average_1min_before": round(load, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "platform": platform.platform()},
    }
    write_json(args.out / "track.json", doc)
    print(f"wrote {args.out / 'track.json'}: worst error {worst:.4f} pp")


if __name__ == "__main__":
    main()
