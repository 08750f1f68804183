#!/usr/bin/env bash
# Re-process every scan folder (any folder holding camera.yaml) under a directory.
# Scans whose stages are up to date (same config, inputs and tool versions) are skipped.
#   scripts/reprocess_all.sh /data/study [PRESET] [JOBS]
set -euo pipefail
root=${1:?usage: reprocess_all.sh DIR [PRESET] [JOBS]}
preset=${2:-}
jobs=${3:-1}
LIMBSCAN=${LIMBSCAN:-limbscan}
args=(batch "$root" --jobs "$jobs" --results "$root/batch_results.csv")
[ -n "$preset" ] && args+=(--preset "$preset")
exec "$LIMBSCAN" "${args[@]}"
