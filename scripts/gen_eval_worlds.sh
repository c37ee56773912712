#!/bin/bash
# Held-out evaluation towns (seeds 201..; training towns use 101..., the demo 301...).
cd "$(dirname "$0")/.."
for spec in suburb:201 downtown:202 rural:203; do
  style=${spec%%:*}; seed=${spec##*:}
  out=data/eval/${style}_${seed}
  if [ -f $out/world.json ]; then continue; fi
  nice -n 10 .venv/bin/sibcl-fg synth --town $style --seed $seed --drives 1 --frames 120 --size 400 --out $out.tmp > data/gen_eval_${style}_${seed}.log 2>&1 && mv $out.tmp $out
done
echo done > data/gen_eval.done
