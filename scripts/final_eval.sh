#!/bin/bash
# Evaluate a model end to end (single-frame Table I on the validation and the nine held-out
# towns in both modes, with crop jitter and from the true pose; the fix calibration on the
# validation towns; then the sequential runs). Used for the README numbers; writes outputs/.
#   scripts/final_eval.sh CHECKPOINT [val|table1|single]   (val: the validation towns' runs
#                           only, e.g. two checkpoints' $EV/search/<town> for
#                           scripts/compare_checkpoints.py; table1: stop after the Table I runs;
#                           single: after the single-frame part)
#   MODES="search lm" (default both; "search" alone: the default mode only)
#   EV=outputs/eval_final (where the single-frame runs go), EVAL_OVERRIDES="key=value ..."
#   (added to every evaluate, e.g. model.norm_stats=batch)
# Worlds: scripts/gen_worlds.sh val and test (120 frames a town). The paper's protocol:
# +-10 m / +-30 deg priors (--init-seed 1), the crop at the GPS point, 5000 points, a 512 px
# crop; the ground image at 624 x 192 px, the size smooth runs at (better than the bundled
# model's training size 416 x 128 on the validation towns: README, "Image size").
set -euo pipefail
cd "$(dirname "$0")/.."
CK=${1:?checkpoint}
BIN=.venv/bin
EV=${EV:-outputs/eval_final}
read -r -a EXTRA <<< "${EVAL_OVERRIDES:-}"
VAL="suburb_201 downtown_202 rural_203"
TEST="suburb_401 downtown_402 rural_403 suburb_404 downtown_405 rural_406 suburb_407 downtown_408 rural_409"
step() { echo "[final_eval] $(date +%H:%M:%S) $*" >&2; }
split_of() { [ -f "$1/eval_sub_files.txt" ] || cut -d' ' -f1 "$1/test1_files.txt" > "$1/eval_sub_files.txt"; echo "$1/eval_sub_files.txt"; }
where() { case " $VAL " in *" $1 "*) echo data/val/$1 ;; *) echo data/test/$1 ;; esac; }
ev() {  # ev OUT TOWN [overrides / options ...]
  local out=$1 t=$2; shift 2
  [ -f "$out/metrics.json" ] && return 0
  local d; d=$(where "$t"); mkdir -p "$(dirname "$out")"
  $BIN/sibcl-fg evaluate --data "$d" --split "$(split_of "$d")" --checkpoint "$CK" --init-seed 1 \
    --out "$out" sample.n_points=5000 sample.sat_size_px=512 "sample.image_size=[624,192]" "${EXTRA[@]}" "$@" \
    > "$out.log" 2>&1
}
mkdir -p $EV
[ "${2:-}" = val ] && TEST=""
for mode in ${MODES:-search lm}; do
  for t in $VAL $TEST; do step "evaluate $mode $t"; ev $EV/$mode/$t $t model.mode=$mode; done
  [ "${2:-}" = val ] && continue
  runs=""; for t in $VAL $TEST; do runs="$runs $t=$EV/$mode/$t"; done
  $BIN/python scripts/table1.py $runs --group-by-style --calibrate-on "${VAL// /,}" \
    --out $EV/table1_$mode.json > $EV/table1_$mode.md
done
[ "${2:-}" = val ] && { step "validation runs done"; exit 0; }
[ "${2:-}" = table1 ] && { step "Table I runs done"; exit 0; }
for t in $TEST; do step "jitter $t"; ev $EV/jitter10/$t $t sample.crop_jitter_m=10; done
for t in $TEST; do
  step "from the truth $t"
  ev $EV/truth/$t $t --init-lateral 0 --init-longitudinal 0 --init-yaw 0
done
runs=""; for t in $TEST; do runs="$runs $t=$EV/jitter10/$t"; done
$BIN/python scripts/table1.py $runs --group-by-style > $EV/table1_jitter10.md
runs=""; for t in $TEST; do runs="$runs $EV/truth/$t"; done
$BIN/python scripts/bias_report.py $runs --out $EV/bias_truth.json > /dev/null
[ "${2:-}" = single ] && { step "single-frame part done"; exit 0; }

drive_of() { ls "$1"/raw_data/*/ | grep _drive_ | head -1; }
for t in $VAL; do
  step "calibration run $t"
  $BIN/sibcl-fg smooth --data data/val/$t --drive "$(drive_of data/val/$t)" --mode single \
    --checkpoint "$CK" --out outputs/calib_final/$t calibration= progress=false > outputs/calib_final_$t.log 2>&1
done
step calibrate
$BIN/sibcl-fg calibrate --run outputs/calib_final/suburb_201 --run outputs/calib_final/downtown_202 \
  --run outputs/calib_final/rural_203 --out outputs/calib_final/calib.json
step "sequences"
$BIN/python scripts/bench_smooth.py --data data/seq/downtown_302 data/seq/rural_303 \
  --modes odometry,single,offline --out outputs/bench_smooth_main.json progress=false > /dev/null
step demo
$BIN/sibcl-fg demo > outputs/demo_final.log 2>&1
step done
