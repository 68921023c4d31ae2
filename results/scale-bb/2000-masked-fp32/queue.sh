#!/usr/bin/env bash
# Issue #10: the 2,000-instance point of the trained-backbone scaling curve in
# the masked setting (the full setting's 2,000 point is bf16, results/scale-bb/
# 2000), fp32 for a machine without native bf16, seed 0. About 6 hours on 2
# cores, measured on an AVX2 EPYC (data and backbone ~1 h 50 min, 20 RRT
# epochs of 466–698 s plus ~3 min of validation each ~4 h): resumable across
# sessions — run it again and `experiment table1` picks up the interrupted run
# at its last epoch (while runs/ survives).
# Builds its data where missing; run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 2000
B=target/release/epirank
date -u +"%FT%T start masked (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-2000 --out runs/t1-2000bb-masked --seeds 1 --settings masked \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-2000bb-masked/table1.md runs/t1-2000bb-masked/table1-masked.md
python3 scripts/keep_results.py save runs/t1-2000bb-masked results/scale-bb/2000-masked-fp32
date -u +"%FT%T done masked"
