#!/bin/bash
# Evaluate a checkpoint on the 360 validation frames (towns 201-203, data/val/<town>/
# eval_sub_files.txt) at the evaluation protocol: 624 x 192 px images, 512 px crop, 5000 points,
# 20 LM iterations, batch norm statistics, prior seed 1; two towns at once.
#   scripts/eval_val_protocol.sh CHECKPOINT OUT_DIR
# writes OUT_DIR/<town>/metrics.json (+ per_frame.csv); a town already done is kept. Compare two
# such folders with `python scripts/compare_checkpoints.py A/suburb_201 B/suburb_201 A/downtown_202
# B/downtown_202 A/rural_203 B/rural_203`.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 2 ] || { echo "usage: $0 CHECKPOINT OUT_DIR" >&2; exit 2; }
ck=$1; root=$2
[ -f "$ck" ] || { echo "$ck: no such checkpoint" >&2; exit 2; }
run() {
  local t=$1 out=$root/$1
  [ -f "$out/metrics.json" ] && return 0
  mkdir -p "$root"
  .venv/bin/sibcl-fg evaluate --data "data/val/$t" --split "data/val/$t/eval_sub_files.txt" \
    --checkpoint "$ck" --init-seed 1 --out "$out" sample.n_points=5000 sample.sat_size_px=512 \
    "sample.image_size=[624,192]" model.norm_stats=batch model.mode=search \
    model.solver.iterations=20 > "$out.log" 2>&1 || { echo "failed: $out (see $out.log)" >&2; return 1; }
}
run suburb_201 & p1=$!
run downtown_202 & p2=$!
wait $p1 && wait $p2 && run rural_203
