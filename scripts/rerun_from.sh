#!/usr/bin/env bash
# Re-run every scan under a directory from a given stage, e.g. after changing the dense
# settings in an overlay:   scripts/rerun_from.sh /data/study dense dense-settings.yaml [JOBS]
# The stages before STAGE must be current (same preset and settings): the run builds on
# them; a stage that is not is named in the scan's error.
set -euo pipefail
root=${1:?usage: rerun_from.sh DIR STAGE [CONFIG.yaml] [JOBS]}
stage=${2:?usage: rerun_from.sh DIR STAGE [CONFIG.yaml] [JOBS]}
config=${3:-}
jobs=${4:-1}
LIMBSCAN=${LIMBSCAN:-limbscan}
args=(batch "$root" --from "$stage" --jobs "$jobs" --results "$root/batch_results_from_${stage}.csv")
[ -n "$config" ] && args+=(--config "$config")
exec "$LIMBSCAN" "${args[@]}"
