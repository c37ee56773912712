#!/bin/bash
# Generate the synthetic worlds of the bundled model's training and evaluation.
#   scripts/gen_worlds.sh train   # 6 towns, seeds 101-106, 2 drives x 150 frames -> data/train/
#   scripts/gen_worlds.sh eval    # 3 held-out towns, seeds 201-203, 1 drive x 120 frames -> data/eval/
# (the demo uses seeds 301+). Each finished world is moved into place, so a rerun resumes.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
  train) specs="suburb:101 downtown:102 rural:103 suburb:104 downtown:105 rural:106"; args="--drives 2 --frames 150" ;;
  eval) specs="suburb:201 downtown:202 rural:203"; args="--drives 1 --frames 120" ;;
  *) echo "usage: $0 train|eval" >&2; exit 2 ;;
esac
for spec in $specs; do
  style=${spec%%:*}; seed=${spec##*:}
  out=data/$1/${style}_${seed}
  [ -f "$out/world.json" ] && continue
  nice -n 10 .venv/bin/sibcl-fg synth --town "$style" --seed "$seed" $args --size 400 \
    --out "$out.tmp" > "data/gen_$1_${style}_${seed}.log" 2>&1
  rm -rf "$out" && mv "$out.tmp" "$out"
done
