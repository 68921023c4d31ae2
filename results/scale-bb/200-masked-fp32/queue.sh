#!/usr/bin/env bash
# Issue #10: the 200-instance point of the trained-backbone scaling curve in
# the masked setting (the full curve has no masked twin), then the full
# setting again, both fp32 (this AVX2 EPYC has no native bf16), seed 0.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
for s in masked full; do
date -u +"%FT%T start $s"
$B experiment table1 --data runs/co3d-retrieve --out runs/t1-200bb-fp32 --seeds 1 --settings $s \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --train-backbone true
cp runs/t1-200bb-fp32/table1.md runs/t1-200bb-fp32/table1-$s.md
date -u +"%FT%T done $s"
done
