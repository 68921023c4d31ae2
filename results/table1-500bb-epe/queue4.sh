#!/usr/bin/env bash
# After queue3: masked seed 0's rrt-finetune and rrt-epe rows (the finished
# rows are read back), then the same table as full's.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
while ! grep -q "done (queue3)" runs/table1-500bb/queue.log; do sleep 10; done
B=target/release/epirank
date -u +"%FT%T start masked (queue4)"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --settings masked \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-finetune,rrt-epe-oracle,rrt-epe \
    --rrt-epochs 20 --precision bf16 --train-backbone true
cp runs/table1-500bb/table1.md runs/table1-500bb/table1-s1-masked.md
date -u +"%FT%T done (queue4)"
