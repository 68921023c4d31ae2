#!/usr/bin/env bash
# Issue #10: the 4,000-instance point of the trained-backbone scaling curve in
# the full setting, the test of where the full curve's least squares put the
# pure RRT's crossing of the global ranking (~4,900 instances, README). bf16
# like the full curve's 200-2,000 points, seed 0, the data of the masked
# 4,000 point (scripts/bench_data.sh 4000). RRT epochs 10 instead of 20: twice
# the instances per epoch, so the same number of steps as the 2,000 point's
# 20 epochs; the backbone keeps the preset's 10 epochs. Resumable: run it
# again and `experiment table1` picks up the interrupted run at its last
# epoch (while runs/ survives). Run from anywhere inside the repository.
# Made from a fresh clone on its second try (the first was lost with its
# machine at RRT epoch 3): 110 min on an AVX-512 BF16 EPYC, 2026-12-24
# (queue.log); no crossing (RRT 93.3 against global 95.6), in the README.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 4000
B=target/release/epirank
date -u +"%FT%T start full (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-4000 --out runs/t1-4000bb --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 10 --precision bf16 --train-backbone true
python3 scripts/keep_results.py save runs/t1-4000bb results/scale-bb/4000
date -u +"%FT%T done full"
