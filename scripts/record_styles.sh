#!/usr/bin/env bash
# Record the paper's two styles for the PB experiment: about 40k samples each (7 x 300 s),
# random target zones (12-30 m/s, stops and launches), alternating the two training tracks.
# Sessions already recorded (same style and seed, complete) are kept.
# Usage: scripts/record_styles.sh SESSIONS_DIR [STYLE ...]   (default: style-a style-b)
set -euo pipefail
out=${1:-runs/style-sessions}
shift || true
styles=${*:-style-a style-b}
for style in $styles; do
  for i in 0 1 2 3 4 5 6; do
    if [ $((i % 2)) -eq 0 ]; then track=ndst-train; else track=circuit-train; fi
    seed=$((100 * i + 7))
    if grep -lq "\"random:$seed\"" "$out/$style"/*/meta.json 2>/dev/null \
       && grep -l "\"random:$seed\"" "$out/$style"/*/meta.json | xargs grep -q '"complete": true'; then
      continue
    fi
    ndst-app record --driver "$style" --track "$track" --autodrive "$style" --duration 300 \
      --target-profile "random:$seed" --seed "$seed" --sessions-dir "$out" 2>/dev/null | tail -1
  done
done
