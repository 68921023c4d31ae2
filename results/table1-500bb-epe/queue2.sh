#!/usr/bin/env bash
# The default-recipe (lever d, bf16) seed-0 groups, full then masked, with
# the rows the bf16 table lacks: rrt-finetune, rrt-epe-oracle, rrt-epe
# (each row resumable; the finished ones are read back).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
for st in full masked; do
  date -u +"%FT%T start $st"
  $B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --settings $st \
      --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-finetune,rrt-epe-oracle,rrt-epe \
      --rrt-epochs 20 --precision bf16 --train-backbone true
  cp runs/table1-500bb/table1.md runs/table1-500bb/table1-s1-$st.md 2>/dev/null || true
done
date -u +"%FT%T done"
