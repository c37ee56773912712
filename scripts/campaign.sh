#!/bin/bash
# The training campaign: merge the training towns generated so far (scripts/gen_worlds.sh train)
# and the validation towns into data/train_all, then train (niced) in stretches of
# max_time_s, resuming from OUT/last.pt; each stretch sees the towns that exist when it starts.
#   scripts/campaign.sh [OUT] [key=value ...]     (default OUT: outputs/campaign)
# Stop it with Ctrl-C or kill: last.pt is at most checkpoint_every steps old.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-outputs/campaign}; shift || true
while true; do
  worlds=$(ls -d data/train/*/ 2>/dev/null | grep -v '\.tmp/$' || true)
  [ -n "$worlds" ] || { echo "no training town in data/train yet" >&2; sleep 60; continue; }
  .venv/bin/python scripts/merge_worlds.py data/train_all $worlds --val data/val/*/ --val-every 3
  resume=""; [ -f "$OUT/last.pt" ] && resume="--resume"
  nice -n 15 .venv/bin/sibcl-fg train --config configs/campaign.yaml --out "$OUT" $resume "$@" \
    >> "$OUT.log" 2>&1 || { echo "train failed, see $OUT.log" >&2; exit 1; }
  [ -f "$OUT/STOP" ] && exit 0
done
