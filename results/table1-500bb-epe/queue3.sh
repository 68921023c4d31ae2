#!/usr/bin/env bash
# Masked seed 0 of the same group, the EPE oracle row only beside the RRT
# (the session's time left: rrt-finetune and rrt-epe are left for later).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
date -u +"%FT%T start masked (queue3)"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --settings masked \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-epe-oracle \
    --rrt-epochs 20 --precision bf16 --train-backbone true
cp runs/table1-500bb/table1.md runs/table1-500bb/table1-s1-masked.md
date -u +"%FT%T done (queue3)"
