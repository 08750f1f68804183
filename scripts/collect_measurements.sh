#!/usr/bin/env bash
# Collect every scan's result/measurements.json under a directory into one CSV
# (one row per scan and axial slice; volume and ROI length repeated on each row).
#   scripts/collect_measurements.sh /data/study measurements.csv [WORK_ROOT]
set -euo pipefail
root=${1:?usage: collect_measurements.sh DIR OUT.csv [WORK_ROOT]}
out=${2:?usage: collect_measurements.sh DIR OUT.csv [WORK_ROOT]}
work_root=${3:-}
PY=${PYTHON:-python3}
"$PY" - "$root" "$out" "$work_root" <<'PYEOF'
import sys
from pathlib import Path
from limbscan.batch import collect_measurements, discover_scans
root, out, work_root = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
n = collect_measurements(discover_scans(root), Path(work_root) if work_root else None, out)
print(f"{n} rows written to {out}")
PYEOF
