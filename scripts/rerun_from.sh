#!/usr/bin/env bash
# Re-run every scan under a directory from a given stage with another preset, e.g. after
# changing the dense settings:  scripts/rerun_from.sh /data/study dense fast [JOBS]
set -euo pipefail
root=${1:?usage: rerun_from.sh DIR STAGE PRESET [JOBS]}
stage=${2:?usage: rerun_from.sh DIR STAGE PRESET [JOBS]}
preset=${3:?usage: rerun_from.sh DIR STAGE PRESET [JOBS]}
jobs=${4:-1}
LIMBSCAN=${LIMBSCAN:-limbscan}
exec "$LIMBSCAN" batch "$root" --from "$stage" --preset "$preset" --jobs "$jobs" \
  --results "$root/batch_results_${preset}.csv"
