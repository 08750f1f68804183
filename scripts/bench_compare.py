"""Benchmark ``limbscan compare`` on two ~200k-vertex meshes.

Builds a reference from a limb phantom (loop-subdivided to about 200k vertices) and a
test mesh from it (Gaussian noise along the normals, a local bump, a random rigid
motion), runs the real CLI (``limbscan compare``) as a subprocess and writes the
wall-clock times and the figures to ``bench/compare.json`` and ``bench/compare.md``.

Usage: python scripts/bench_compare.py [--phantom tf-ischial] [--vertices 200000] [--out bench]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy import sparse
from scipy.spatial.transform import Rotation


def build(phantom: str, target: int, seed: int, workdir: Path) -> tuple[Path, Path, dict[str, float]]:
    from limbscan.synth.phantoms import get_phantom

    ref = get_phantom(phantom).mesh.copy()
    while len(ref.vertices) * 4 <= target * 1.2:
        v, f = trimesh.remesh.subdivide_loop(ref.vertices, ref.faces, iterations=1)
        ref = trimesh.Trimesh(v, f)
    if len(ref.vertices) < target:
        v, f = trimesh.remesh.subdivide_loop(ref.vertices, ref.faces, iterations=1)
        ref = trimesh.Trimesh(v, f)
    rng = np.random.default_rng(seed)
    sigma, bump_h = 0.15, 1.0
    test = ref.copy()
    z = ref.vertices[:, 2]
    band = np.flatnonzero(np.abs(z - (z.max() - 70.0)) < 5.0)  # inside the 150 mm ROI
    top = ref.vertices[band[np.argmax(ref.vertices[band, 0])]]
    bump = bump_h * np.exp(-0.5 * (np.linalg.norm(ref.vertices - top, axis=1) / 5.0) ** 2)
    # Spatially smooth noise (like a reconstruction's low-frequency error), scaled to sigma.
    noise = rng.normal(0, 1.0, len(ref.vertices))
    edges = ref.edges_unique
    n = len(ref.vertices)
    adj = sparse.coo_matrix(
        (np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())), shape=(n, n)
    ).tocsr()
    adj = sparse.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    for _ in range(30):
        noise = 0.5 * noise + 0.5 * (adj @ noise)
    noise *= sigma / noise.std()
    test.vertices = ref.vertices + ref.vertex_normals * (noise + bump)[:, None]
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-50, 50, 3)
    test.apply_transform(T)
    ref_path, test_path = workdir / "ref.ply", workdir / "test.ply"
    ref.export(ref_path)
    test.export(test_path)
    return (
        test_path,
        ref_path,
        {
            "vertices_ref": len(ref.vertices),
            "vertices_test": len(test.vertices),
            "faces_ref": len(ref.faces),
            "noise_sigma_mm": sigma,
            "bump_mm": bump_h,
        },
    )


def run(argv: list[str]) -> tuple[float, float]:
    """Wall-clock and CPU (user + system) seconds of one ``limbscan compare`` process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "limbscan.cli", "compare", *argv]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phantom", default="tf-ischial")
    ap.add_argument("--vertices", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        test, ref, info = build(args.phantom, args.vertices, args.seed, work)
        out_json = work / "c.json"
        base = [str(test), str(ref), "--roi-length", "150", "--json", str(out_json)]
        load = os.getloadavg()[0]
        t_json, cpu_json = run(base)
        t_html, cpu_html = run([*base, "--html", str(work / "c.html")])
        result = json.loads(out_json.read_text())
    fig = result["figures"]
    record = {
        "benchmark": "limbscan compare, two meshes of ~200k vertices, alignment on",
        "phantom": args.phantom,
        **info,
        "seconds_compare_json": round(t_json, 2),
        "seconds_compare_json_html": round(t_html, 2),
        "cpu_seconds_compare_json": round(cpu_json, 2),
        "cpu_seconds_compare_json_html": round(cpu_html, 2),
        "seconds_in_process": round(result["seconds"], 2),
        "load_average_1min_before": round(load, 2),
        "target_seconds": 60.0,
        "meets_target": max(t_json, t_html) < 60.0,
        "figures": {
            k: fig[k]
            for k in (
                "mre_mm",
                "rmse_mm",
                "iqr_mm",
                "hausdorff_mm",
                "mae_deg",
                "volume_error_pct",
                "perimeter_error_pct",
                "icp_fitness",
            )
        },
        "registration_start": result["registration"]["coarse"],
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "command": "python scripts/bench_compare.py",
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.json").write_text(json.dumps(record, indent=2) + "\n")
    md = [
        "# bench: limbscan compare\n",
        f"`{record['command']}` - {args.phantom} phantom, {info['vertices_ref']} / {info['vertices_test']} "
        f"vertices (reference / test), test = smooth noise sigma {info['noise_sigma_mm']} mm + "
        f"{info['bump_mm']} mm bump + random rigid motion; ROI length 150 mm.\n",
        f"Machine: {os.cpu_count()} CPUs shared with other jobs (1-min load average {load:.1f} "
        "before the runs).\n",
        "| run | wall-clock (s) | CPU user+sys (s) | target (wall) |",
        "|---|---|---|---|",
        f"| compare --json | {t_json:.1f} | {cpu_json:.1f} | < 60 |",
        f"| compare --json --html | {t_html:.1f} | {cpu_html:.1f} | < 60 |\n",
        "| figure | value |",
        "|---|---|",
        *[f"| {k} | {v:.4f} |" for k, v in record["figures"].items()],
        "",
    ]
    (args.out / "compare.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
