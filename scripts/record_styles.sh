#!/usr/bin/env bash
# Record the two paper styles for the PB experiment: about 40k samples each (7 x 300 s),
# random target zones (12-30 m/s, stops and launches), alternating the two training tracks.
# Usage: scripts/record_styles.sh SESSIONS_DIR [SESSIONS_PER_STYLE]
set -euo pipefail
out=${1:-runs/style-sessions}
n=${2:-7}
for style in style-a style-b; do
  for i in $(seq 0 $((n - 1))); do
    if [ $((i % 2)) -eq 0 ]; then track=ndst-train; else track=circuit-train; fi
    seed=$((100 * i + 7))
    ndst-app record --driver "$style" --track "$track" --autodrive "$style" --duration 300 \
      --target-profile "random:$seed" --seed "$seed" --sessions-dir "$out" 2>/dev/null | tail -1
  done
done
