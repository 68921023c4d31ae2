#!/usr/bin/env bash
# Seed 1 of the finetune / EPE group on the default recipe (issue #10): full, then masked.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
for s in full masked; do
date -u +"%FT%T start $s seed 1"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --first-seed 1 --settings $s \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-finetune,rrt-epe-oracle,rrt-epe \
    --rrt-epochs 20 --precision bf16 --train-backbone true
cp runs/table1-500bb/table1.md runs/table1-500bb/table1-seed1-$s.md
date -u +"%FT%T done $s seed 1"
done
