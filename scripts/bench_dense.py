"""Benchmark of the built-in dense backend on a synthetic scan with exact ground truth.

Views are built from the ground truth (``ground_truth/cameras.json`` poses, frames
decoded from ``video.mp4`` at those indices, ``ground_truth/masks/object`` masks),
so the figure measures the dense stage alone, independent of SfM. The stage bounds its
depth search by the SfM points on the limb; here ``--sparse gt`` (the default) stands in
for them with ground-truth surface vertices (``none``: an unbounded search). Accuracy: the raw
mesh against ``ground_truth/limb.ply``, both cut at z > ``--cut`` mm (above the base);
mesh→GT distances of area-uniform surface samples give RMSE / P95 / max, and the
symmetric Hausdorff distance is the larger of the two one-sided maxima.

    python scripts/bench_dense.py /tmp/limbscan-cache/tt-conical-ci-0 --preset ci --out bench.json

With ``--mesh`` it reconstructs nothing and only measures a given mesh (e.g. a pipeline
run's ``05_dense/mesh.ply``) against the scan's ground truth, at each ``--cut``:

    python scripts/bench_dense.py /tmp/lb/cache/tt-conical-ci-0 \
        --mesh /tmp/lb/work/tt-conical-ci-0/05_dense/mesh.ply --cut 2 10 25
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import open3d as o3d
import trimesh

from limbscan.config import load_preset
from limbscan.dense.builtin import builtin_params, reconstruct
from limbscan.dense.views import View
from limbscan.inputs import InputFolder
from limbscan.memory import PeakMemory
from limbscan.stages.dense import write_outputs


def load_gt_views(scan: Path, max_views: int, masks: str = "object") -> list[View]:
    truth = InputFolder(scan)
    cams = truth.load_truth_cameras()
    mask_dir = truth.truth_masks_dir(masks)
    frames = {f["index"]: f for f in cams["frames"] if (mask_dir / f"frame_{f['index']:06d}.png").is_file()}
    idx = sorted(frames)
    if len(idx) > max_views:
        idx = [idx[i] for i in np.linspace(0, len(idx) - 1, max_views).round().astype(int)]
    wanted = set(idx)
    images: dict[int, np.ndarray] = {}
    video = scan / "video.mp4"
    if video.is_file():
        with av.open(str(video)) as container:
            for i, frame in enumerate(container.decode(video=0)):
                if i in wanted:
                    images[i] = frame.to_ndarray(format="bgr24")
                if i >= max(wanted):
                    break
    else:
        photos = sorted(truth.photos_dir.glob("*.jpg"))
        for i in wanted:
            images[i] = cv2.imread(str(photos[i]))
    views = []
    for i in idx:
        f = frames[i]
        mask = cv2.imread(str(mask_dir / f"frame_{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 127
        views.append(View(f"frame_{i:06d}.png", images[i], mask, np.array(f["K"], float),
                          np.array(f["R"], float), np.array(f["t"], float)))
    return views


def _scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                    o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return s


def _samples(mesh: trimesh.Trimesh, cut: float, n: int) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts[pts[:, 2] > cut], dtype=np.float32)


def accuracy(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, cut: float, n: int = 300_000) -> dict[str, float]:
    a = _samples(mesh, cut, n)
    b = _samples(gt, cut, n)
    d_ab = _scene(gt).compute_distance(o3d.core.Tensor(a)).numpy()
    d_ba = _scene(mesh).compute_distance(o3d.core.Tensor(b)).numpy()
    # Signed error along the GT normal: positive outside.
    occ = _scene(gt).compute_signed_distance(o3d.core.Tensor(a)).numpy()
    return {"rmse_mm": float(np.sqrt(np.mean(d_ab ** 2))), "mean_signed_mm": float(occ.mean()),
            "p95_mm": float(np.percentile(d_ab, 95)), "max_mesh_to_gt_mm": float(d_ab.max()),
            "max_gt_to_mesh_mm": float(d_ba.max()),
            "hausdorff_mm": float(max(d_ab.max(), d_ba.max())),
            "gt_coverage_1mm": float((d_ba < 1.0).mean())}


def accuracy_by_cut(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, cuts: list[float]
                    ) -> dict[str, dict[str, float]]:
    """:func:`accuracy` above each cut height, keyed ``z>CUT``."""
    return {f"z>{c:g}": {k: round(v, 4) for k, v in accuracy(mesh, gt, c).items()} for c in cuts}


def _emit(result: dict[str, Any], out: Path | None) -> None:
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        out.write_text(text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scan", type=Path, help="synthetic scan folder (limbscan synth output)")
    ap.add_argument("--preset", default="ci", help="pipeline preset for the dense settings")
    ap.add_argument("--views", type=int, default=150, help="posed views handed to the stage")
    ap.add_argument("--voxel", type=float, default=None, help="override dense.voxel_mm")
    ap.add_argument("--num-views", type=int, default=None, help="override dense.num_views")
    ap.add_argument("--max-image-size", type=int, default=None, help="override dense.max_image_size")
    ap.add_argument("--carve-views", type=int, default=None, help="override dense.carve_views")
    ap.add_argument("--cut", type=float, nargs="+", default=[2.0],
                    help="compare above this height (mm); several give one result each "
                         "(accuracy_by_cut; accuracy is the first)")
    ap.add_argument("--mesh", type=Path, default=None,
                    help="measure this mesh against the ground truth instead of reconstructing")
    ap.add_argument("--masks", default="object", choices=("object", "limb"),
                    help="ground-truth masks to use (the pipeline's masks cover limb + base)")
    ap.add_argument("--sparse", default="gt", choices=("gt", "none"),
                    help="points that bound the depth search (the stage uses the SfM points; "
                         "gt: 5000 ground-truth surface vertices stand in for them)")
    ap.add_argument("--out", type=Path, default=None, help="JSON results file")
    ap.add_argument("--save", type=Path, default=None, help="folder for mesh.ply / points.ply")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    gt = trimesh.load(str(InputFolder(args.scan).truth_mesh), force="mesh")
    if args.mesh is not None:
        mesh = trimesh.load(str(args.mesh), force="mesh")
        _emit({"scan": str(args.scan), "mesh": str(args.mesh), "watertight": bool(mesh.is_watertight),
               "accuracy_by_cut": accuracy_by_cut(mesh, gt, args.cut)}, args.out)
        return 0
    cfg = load_preset(args.preset).dense
    params = builtin_params(cfg)
    over = {k: v for k, v in (("voxel_mm", args.voxel), ("num_views", args.num_views),
                              ("max_image_size", args.max_image_size),
                              ("carve_views", args.carve_views)) if v is not None}
    if over:
        import dataclasses

        params = dataclasses.replace(params, **over)
    t0 = time.perf_counter()
    views = load_gt_views(args.scan, args.views, args.masks)
    load_s = time.perf_counter() - t0
    sparse = None
    if args.sparse == "gt":
        rng = np.random.default_rng(0)
        idx = rng.choice(len(gt.vertices), min(5000, len(gt.vertices)), replace=False)
        sparse = np.asarray(gt.vertices[idx], np.float64).T
    with PeakMemory() as mem:
        t1 = time.perf_counter()
        result = reconstruct(views, params, sparse)
        wall = time.perf_counter() - t1
    by_cut = accuracy_by_cut(result.mesh, gt, args.cut)
    out = {"scan": str(args.scan), "preset": args.preset, "views": len(views), "sparse": args.sparse,
           "image_size": list(views[0].size), "params": {k: getattr(params, k) for k in
                                                        ("max_image_size", "num_views", "voxel_mm",
                                                         "pairs_per_view", "carve_views")},
           "stage_wall_s": round(wall, 1), "decode_s": round(load_s, 1),
           "peak_memory_mb": round(mem.peak_mb, 1), "cut_z_mm": args.cut[0],
           "accuracy": next(iter(by_cut.values())), "accuracy_by_cut": by_cut,
           "watertight": bool(result.mesh.is_watertight), "report": result.report}
    out["report"].pop("pairs", None)
    out["report"].pop("reference_views", None)
    _emit(out, args.out)
    if args.save:
        from limbscan.scanfolder import ScanFolder

        class _Dir(ScanFolder):
            def stage_dir(self, stage: str) -> Path:
                return Path(args.save)

        write_outputs(_Dir(args.scan, args.save.parent / (args.save.name + ".work")), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
