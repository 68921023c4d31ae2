#!/usr/bin/env bash
# Issue #10: the 4,000-instance point of the trained-backbone scaling curve in
# the masked setting, the test of where the masked curve's least squares put
# the pure RRT's crossing of the global ranking (~3,600 instances, README).
# fp32 for a machine without native bf16, seed 0. RRT epochs 10 instead of 20:
# twice the instances per epoch, so the same number of steps as the 2,000
# point's 20 epochs (whose best validation epoch was 9); the backbone keeps the
# preset's 10 epochs. About 8 hours on 2 cores, measured in part on an AVX2
# EPYC (data 13 min, extraction and head 22, backbone epochs of 925-1040 s
# plus ~8 min of validation ~4 h 10 min; the RRT estimated at ~3.5 h), so
# several sessions: resumable — run it again and `experiment table1` picks up
# the interrupted run at its last epoch (while runs/ survives).
# Made on its second try (the first run folder was lost): about 2 h
# on an AVX-512 BF16 EPYC over two sessions, 2026-12-24 (queue.log); the
# result, no crossing (RRT 91.1 against global 93.1), is in the README.
# Builds its data where missing; run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 4000
B=target/release/epirank
date -u +"%FT%T start masked (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-4000 --out runs/t1-4000bb-masked --seeds 1 --settings masked \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 10 --precision fp32 --train-backbone true
cp runs/t1-4000bb-masked/table1.md runs/t1-4000bb-masked/table1-masked.md
python3 scripts/keep_results.py save runs/t1-4000bb-masked results/scale-bb/4000-masked-fp32
date -u +"%FT%T done masked"
