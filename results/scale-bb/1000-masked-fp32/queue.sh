#!/usr/bin/env bash
# Issue #10: the 1,000-instance point of the trained-backbone scaling curve in
# the masked setting (the full curve's 1,000 point is bf16 on an AVX-512 BF16
# EPYC), fp32 (this AVX2 EPYC has no native bf16), seed 0. Resumable: run it
# again and `experiment table1` picks up the interrupted run at its last epoch.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
date -u +"%FT%T start masked"
$B experiment table1 --data runs/co3d-retrieve-1000 --out runs/t1-1000bb-masked --seeds 1 --settings masked \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --train-backbone true
cp runs/t1-1000bb-masked/table1.md runs/t1-1000bb-masked/table1-masked.md
python3 scripts/keep_results.py save runs/t1-1000bb-masked results/scale-bb/1000-masked-fp32
date -u +"%FT%T done masked"
