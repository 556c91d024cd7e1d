#!/bin/bash
# One lap at a target that takes a road's curves past the sloppy persona's own limit, for
# docs/results.md ("A take with excursions off the road"): the BDM alone, the persona, and
# its seed-0 and seed-1 PBs trained with the excursions left out (runs/exc-models, the default)
# and kept (runs/inc-models). Run from the repository with the venv active, after
#   scripts/evaluate_personas.py ... --out runs/exc --models-dir runs/exc-models and
#   ... --out runs/inc --models-dir runs/inc-models --recipe leave_out_excursions=false.
# Usage: bash scripts/stress_excursions.sh [TRACK] [TARGET_MPS]   (circuit-test 25)
set -e
T=${1:-circuit-test}; V=${2:-25}
OUT=runs/stress-$T-$V
P="persona:sporty:curve_ay_mps2=4.5,curve_speed_ratio=0.95"
run() { ndst-app drive --track $T --target-speed $V --laps 1 --out $OUT/$1 --models-dir $2 --policy "$3" > $OUT/$1.log 2>&1; }
mkdir -p $OUT
run bdm runs/exc-models baseline &
run persona runs/exc-models "scripted:$P"
wait
for s in 0 1; do
  d=eval-p-sporty-curve_ay_mps2-4.5-curve_speed_r-guided-s$s
  run exc-s$s runs/exc-models "personal:$d" &
  run inc-s$s runs/inc-models "personal:$d"
  wait
done
for d in "$OUT"/*/*/*/; do
  echo "$d"
  ndst-app metrics "$d" | grep -E "^(off_road_events|off_road_steps|mean_speed_mps|ay_p95_abs_mps2) "
done
