#!/bin/bash
# training towns: seeds 101.. (evaluation towns use 201.., the demo 301..)
cd /work/main
for spec in suburb:101 downtown:102 rural:103 suburb:104 downtown:105 rural:106; do
  style=${spec%%:*}; seed=${spec##*:}
  out=data/train/${style}_${seed}
  if [ -f $out/world.json ]; then continue; fi
  nice -n 10 .venv/bin/sibcl-fg synth --town $style --seed $seed --drives 2 --frames 150 --size 400 --out $out.tmp > data/gen_${style}_${seed}.log 2>&1 && mv $out.tmp $out
done
echo done > data/gen_train.done
