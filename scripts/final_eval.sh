#!/bin/bash
# Evaluate the bundled model end to end (single-frame Table I, fix calibration, sequences,
# demo, fusion-only benchmark). Used for the README numbers; each step writes under outputs/.
#   scripts/final_eval.sh CHECKPOINT
set -euo pipefail
cd "$(dirname "$0")/.."
CK=${1:?checkpoint}
BIN=.venv/bin
drive_of() { ls "$1"/raw_data/*/ | grep _drive_ | head -1; }
step() { echo "[final_eval] $(date +%H:%M:%S) $*" >&2; }

step bundle; $BIN/python scripts/bundle_model.py "$CK"
for t in suburb_201 downtown_202 rural_203; do
  step "evaluate $t"
  $BIN/sibcl-fg evaluate --data data/eval/$t --split data/eval/$t/eval_sub_files.txt --init-seed 1 \
    --out outputs/eval_final/$t sample.n_points=5000 sample.sat_size_px=512 > outputs/eval_final_$t.log 2>&1
done
for t in suburb_201 downtown_202 rural_203; do
  step "calibration run $t"
  $BIN/sibcl-fg smooth --data data/eval/$t --drive "$(drive_of data/eval/$t)" --mode single \
    --out outputs/calib_final/$t calibration= progress=false > outputs/calib_final_$t.log 2>&1
done
step calibrate
$BIN/sibcl-fg calibrate --run outputs/calib_final/suburb_201 --run outputs/calib_final/downtown_202 \
  --run outputs/calib_final/rural_203 --out sibcl_fg/assets/sibcl_default_calib.json
$BIN/python scripts/bundle_model.py "$CK" --eval suburb_201=outputs/eval_final/suburb_201/metrics.json \
  downtown_202=outputs/eval_final/downtown_202/metrics.json rural_203=outputs/eval_final/rural_203/metrics.json
step "sequences"
$BIN/python scripts/bench_smooth.py --data data/seq/downtown_302 data/seq/rural_303 \
  --modes odometry,single,offline --out outputs/bench_smooth_main.json progress=false > /dev/null
step "outliers"
$BIN/python scripts/bench_smooth.py --data data/seq/downtown_302 --modes offline --label outliers20 \
  --out outputs/bench_smooth_outliers.json progress=false fix_outlier_fraction=0.2 > /dev/null
step "outage"
$BIN/python scripts/bench_smooth.py --data data/seq/downtown_302 --modes offline --label gap30 \
  --out outputs/bench_smooth_gap.json progress=false "outages_s=[[5,35]]" > /dev/null
step demo
$BIN/sibcl-fg demo > outputs/demo_final.log 2>&1
step "fusion benchmark"
$BIN/python scripts/bench_fusion.py --fix-errors outputs/eval_final/*/per_frame.csv \
  --out outputs/bench_fusion_final.json > /dev/null
step done
