#!/usr/bin/env python3
"""Kill -9 at random moments in every stage of a real run, resume, and compare.

On one synthetic scan (default: tt-conical, ``ci``), an uninterrupted run gives the
reference figures and each stage's duration. Then, for every stage, three runs of
``limbscan run`` on a second work folder are killed with SIGKILL at a random moment inside
that stage (seeded); after each kill every published stage folder must carry a
``done.json`` whose output manifest verifies (nothing damaged is trusted). A last run
resumes to the end, and its figures against the ground truth are compared with the
reference run's (COLMAP's threads make reruns differ slightly: the spread is reported).
Writes ``bench/kill_resume.json``.

    .venv/bin/python scripts/bench_kill_resume.py --cache bench/cache --out bench
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from limbscan.fileio import read_json_dict, write_json
from limbscan.inputs import InputFolder
from limbscan.logs import setup_console
from limbscan.manifest import check_manifest
from limbscan.pipeline import compare_with_truth, run_scan
from limbscan.runner import STAGE_NAMES
from limbscan.scanfolder import ScanFolder
from limbscan.synth import synthesize

FIGURES = ("mre_mm", "rmse_mm", "hausdorff_mm", "volume_error_pct", "perimeter_error_max_abs_pct")


def figures(scan: Path, work: Path, preset: str) -> dict[str, float]:
    result = run_scan(scan, work, preset)
    data = compare_with_truth(result).to_json()["figures"]
    return {k: round(float(data[k]), 4) for k in FIGURES}


def check_published(folder: ScanFolder) -> list[str]:
    """Stage folders in place without a valid done.json or with outputs off their manifest."""
    bad = []
    for stage in STAGE_NAMES:
        root = folder.final_stage_dir(stage)
        if not root.exists():
            continue
        done = read_json_dict(folder.done_file(stage))
        problem = ("no done.json" if done is None
                   else check_manifest(root, done.get("outputs")))
        if problem:
            bad.append(f"{stage}: {problem}")
    return bad


def kill_during(scan: Path, work: Path, preset: str, stage: str, delay: float) -> bool:
    """Start a run, wait until ``stage`` starts, kill it ``delay`` s later; True if killed."""
    argv = [str(Path(sys.executable).parent / "limbscan"), "run", str(scan), "--work", str(work),
            "--preset", preset]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    assert proc.stderr is not None
    started = False
    for line in proc.stderr:
        if f"{stage} " in line and "running:" in line:
            started = True
            break
    if started:
        time.sleep(delay)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return True
    proc.wait()
    return False


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--phantom", default="tt-conical")
    ap.add_argument("--preset", default="ci")
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic scan")
    ap.add_argument("--kill-seed", type=int, default=1, help="seed of the kill moments")
    ap.add_argument("--kills", type=int, default=3, help="kills per stage")
    ap.add_argument("--cache", type=Path, default=Path("bench/cache"))
    ap.add_argument("--out", type=Path, default=Path("bench"))
    args = ap.parse_args()
    setup_console()
    scan = args.cache / f"{args.phantom}-{args.preset}-{args.seed}"
    if not InputFolder(scan).has_ground_truth():
        synthesize(args.phantom, scan, preset=args.preset, seed=args.seed)
    base = args.out / "kill_resume"
    ref_work, work = base / "reference", base / "killed"
    t0 = time.perf_counter()
    reference = figures(scan, ref_work, args.preset)
    timings = read_json_dict(ScanFolder(scan, ref_work).timings_file) or {}
    seconds = {s: float(timings["stages"][s]["seconds"]) for s in STAGE_NAMES}
    rng = random.Random(args.kill_seed)
    kills: list[dict[str, Any]] = []
    for stage in STAGE_NAMES:
        for _ in range(args.kills):
            delay = rng.uniform(0.0, 0.9) * seconds[stage]
            killed = kill_during(scan, work, args.preset, stage, delay)
            bad = check_published(ScanFolder(scan, work))
            kills.append({"stage": stage, "delay_s": round(delay, 2), "killed": killed,
                          "damaged_but_published": bad})
            print(f"{stage}: kill at {delay:.1f} s -> {'killed' if killed else 'finished'}; "
                  f"{'OK' if not bad else bad}", file=sys.stderr)
    resumed = figures(scan, work, args.preset)
    report = {
        "scan": f"{args.phantom}-{args.preset}-{args.seed}", "kill_seed": args.kill_seed,
        "reference": reference, "resumed": resumed,
        "difference": {k: round(resumed[k] - reference[k], 4) for k in FIGURES},
        "kills": kills, "killed": sum(k["killed"] for k in kills),
        "damaged_published": sum(bool(k["damaged_but_published"]) for k in kills),
        "stage_seconds": seconds, "total_s": round(time.perf_counter() - t0, 1),
    }
    write_json(args.out / "kill_resume.json", report)
    print(json.dumps({k: report[k] for k in ("reference", "resumed", "difference", "killed",
                                              "damaged_published")}, indent=2))
    return 0 if report["damaged_published"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
