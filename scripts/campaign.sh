#!/bin/bash
# The training campaign: merge the training towns generated so far (scripts/gen_worlds.sh train)
# and the validation towns into data/train_all, then train (niced) in stretches of
# max_time_s, resuming from OUT/last.pt; each stretch sees the towns that exist when it starts.
#   scripts/campaign.sh [OUT] [key=value ...]     (default OUT: outputs/campaign)
# Stop it with Ctrl-C or kill: last.pt is at most checkpoint_every steps old.
# The committed state of the campaign lives in campaign/ (last.pt, best.pt, log.jsonl,
# config.yaml, curve.csv): a fresh OUT starts from it, so a new session resumes the campaign;
# scripts/campaign_save.sh copies OUT back there before a stop.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-outputs/campaign}; shift || true
# with the kernel's autogroup scheduling, nice only ranks processes of one session: lower this
# session's group too, so that tests and benchmarks started elsewhere keep the cores
[ -w /proc/self/autogroup ] && echo 19 > /proc/self/autogroup 2>/dev/null || true
if [ ! -f "$OUT/last.pt" ] && [ -f campaign/last.pt ]; then
  mkdir -p "$OUT"
  for f in last.pt best.pt log.jsonl config.yaml; do [ -f "campaign/$f" ] && cp "campaign/$f" "$OUT/$f"; done
  echo "resuming the committed campaign (campaign/last.pt) in $OUT" >&2
fi
while true; do
  # finished towns only (world.json written last; a killed synth leaves INCOMPLETE or *.tmp)
  worlds=$(for d in data/train/*/; do [ -f "$d/world.json" ] && echo "$d"; done || true)
  [ -n "$worlds" ] || { echo "no training town in data/train yet" >&2; sleep 60; continue; }
  .venv/bin/python scripts/merge_worlds.py data/train_all $worlds --val data/val/*/ --val-every 3
  resume=""; [ -f "$OUT/last.pt" ] && resume="--resume"
  nice -n 15 .venv/bin/sibcl-fg train --config configs/campaign.yaml --out "$OUT" $resume "$@" \
    >> "$OUT.log" 2>&1 || { echo "train failed, see $OUT.log" >&2; exit 1; }
  [ -f "$OUT/STOP" ] && exit 0
done
