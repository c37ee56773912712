#!/bin/bash
# Generate the synthetic worlds of training, validation and held-out evaluation.
#   scripts/gen_worlds.sh train   # 16 towns (4 suburb, 4 downtown, 8 rural), seeds 101-123,
#                                 # 2 drives x 150 frames; rural 120-123 (thirteenth session,
#                                 # with the rural relief) because the campaign's rural error
#                                 # rose while it trained on four rural towns
#                                 # (TRAIN_FRAMES=60: fewer; seeds chosen so that no two towns of
#                                 # train + val share a date folder: they are merged)
#   scripts/gen_worlds.sh val     # 3 validation towns, seeds 201-203, 1 drive x 120 frames
#   scripts/gen_worlds.sh test    # 9 held-out towns (3 per style), seeds 401-409, 1 drive x 120
#   scripts/gen_worlds.sh seq     # 3 held-out sequential towns (one per style), seeds 501-503,
#                                 # 1 drive x 300 frames (the sequential issue's drives)
#   scripts/gen_worlds.sh seqval  # rural 203 again, into data/seqval: the sequential choices'
#                                 # rural validation town with the rural ground relief, where
#                                 # data/val/rural_203 predates it and stays the campaign's
#   scripts/gen_worlds.sh seqval300  # 9 more validation towns for the sequential choices (three
#                                 # per style), seeds 211-219, 1 drive x 300 frames, as long as
#                                 # the held-out drives the goals are measured on
# Models and settings are chosen on `val` only; `test` is reported, never tuned on. The demo
# uses seeds 301+. Each finished world is moved into place, so a rerun resumes; JOBS=2 runs
# two towns at once.
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
  train) specs="downtown:101 suburb:105 rural:109 downtown:102 suburb:106 rural:113
                downtown:103 suburb:107 rural:111 downtown:104 suburb:108 rural:112
                rural:120 rural:121 rural:122 rural:123"
         args="--drives 2 --frames ${TRAIN_FRAMES:-150}" ;;
  val) specs="suburb:201 downtown:202 rural:203"; args="--drives 1 --frames 120" ;;
  test) specs="suburb:401 downtown:402 rural:403 suburb:404 downtown:405 rural:406
               suburb:407 downtown:408 rural:409"; args="--drives 1 --frames 120" ;;
  seq) specs="suburb:501 downtown:502 rural:503"; args="--drives 1 --frames 300" ;;
  seqval) specs="rural:203"; args="--drives 1 --frames 120" ;;
  seqval300) specs="suburb:211 downtown:212 rural:213 rural:214 downtown:215 suburb:216 suburb:217 downtown:218 rural:219"; args="--drives 1 --frames 300" ;;
  *) echo "usage: $0 train|val|test|seq|seqval|seqval300" >&2; exit 2 ;;
esac
mkdir -p "data/$1"
gen() {
  local style=${1%%:*} seed=${1##*:}
  local out=data/$2/${style}_${seed}
  [ -f "$out/world.json" ] && return 0
  rm -rf "$out.tmp"
  # moved into place only when synth succeeded (a killed or failed town stays *.tmp, redone next run)
  if nice -n 10 .venv/bin/sibcl-fg synth --town "$style" --seed "$seed" $3 --size 400 \
      --out "$out.tmp" > "data/gen_$2_${style}_${seed}.log" 2>&1; then
    mv "$out.tmp" "$out"
  else
    echo "synth failed for $out, see data/gen_$2_${style}_${seed}.log" >&2; return 1
  fi
}
export -f gen
printf '%s\n' $specs | xargs -P "${JOBS:-1}" -I{} bash -c "gen {} $1 '$args'"
