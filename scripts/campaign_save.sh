#!/bin/bash
# Copy the campaign's state from OUT (default outputs/campaign) into campaign/ for committing:
# last.pt and best.pt (each must be <= 25 MB), log.jsonl, config.yaml; then the curve.
#   scripts/campaign_save.sh [OUT] [--eval STEP=EVAL_DIR ...]   (extra points of the curve)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-outputs/campaign}; shift || true
mkdir -p campaign
for f in last.pt best.pt; do
  [ -f "$OUT/$f" ] || continue
  size=$(stat -c %s "$OUT/$f")
  [ "$size" -le $((25 * 1024 * 1024)) ] || { echo "$OUT/$f is $size bytes (> 25 MB)" >&2; exit 1; }
  cp "$OUT/$f" "campaign/$f.tmp" && mv "campaign/$f.tmp" "campaign/$f"
done
for f in log.jsonl config.yaml; do [ -f "$OUT/$f" ] && cp "$OUT/$f" "campaign/$f"; done
.venv/bin/python scripts/campaign_curve.py --log "$OUT/log.jsonl" --out campaign/curve.csv \
  --png campaign/curve.png "$@"
