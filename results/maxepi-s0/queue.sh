#!/usr/bin/env bash
# Issue #10: the Max-Epipolar row of the fp32 Table 1 (500 training
# instances) for seed 0, which the kept table lacks (seed 0's groups were
# first trained on another machine kind). On the AMD EPYC AVX2 kind the
# seed-0 head and backbone retrain bit for bit (fingerprints 0f25fe1a60b9189c
# full, dc6829575da82600 masked), so this row pairs with the kept seed-0 rows
# of results/table1-500bb-fp32 — check the fingerprint in the run's
# metrics before pairing. Builds its data where missing; resumable: run it
# again and `experiment table1` picks up an interrupted run at its last epoch.
# Run from anywhere inside the repository. SETTINGS="full masked" for both.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 500
B=target/release/epirank
for st in ${SETTINGS:-full}; do
date -u +"%FT%T start $st"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/t1-500bb-maxepi-s0 --seeds 1 --settings $st \
    --methods global-pretrained,global-trained,rrt-maxepi --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-500bb-maxepi-s0/table1.md runs/t1-500bb-maxepi-s0/table1-$st.md
python3 scripts/keep_results.py save runs/t1-500bb-maxepi-s0 results/maxepi-s0
date -u +"%FT%T done $st"
done
