#!/usr/bin/env bash
# Issue #10: a steps-matched control for the full setting's scaling curve.
# Every point of that curve trains the RRT 20 epochs, so its number of steps
# grows with the instances: the 4,000 point (pure RRT -1.3 under the global
# ranking) took four times the steps of the 1,000 point (-10.7). This trains
# the 1,000 point's RRT for 80 epochs -- the 4,000 point's number of steps
# on a quarter of its instances; the learning rate decays over the 80 --
# to tell how much of the curve's closing is data and how much is steps.
# Everything else as the 1,000 point (results/scale-bb/1000): bf16, seed 0,
# the preset's 10 backbone epochs, the data of scripts/bench_data.sh 1000,
# the epoch and w chosen on validation. The global rows are retrained (no
# run folder of the 1,000 point survives) and should repeat its 92.4.
# Made 2026-12-24 15:40-17:01 on an AVX-512 BF16 EPYC (queue.log): the
# global rows repeated the 1,000 point's exactly (92.4); pure RRT 85.9
# (-6.5; -10.7 with 20 epochs, -1.3 at 4,000 with 20), fused 92.5 (+0.1);
# in the README.
# Resumable: run it again and `experiment table1` picks up at the last
# finished epoch (while runs/ survives). Run from anywhere inside the
# repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 1000
B=target/release/epirank
date -u +"%FT%T start full, 80 RRT epochs (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-1000 --out runs/t1-1000bb-r80 --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 80 --precision bf16 --train-backbone true
python3 scripts/keep_results.py save runs/t1-1000bb-r80 results/scale-bb/1000-r80
date -u +"%FT%T done full, 80 RRT epochs"
