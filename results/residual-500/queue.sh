#!/usr/bin/env bash
# Issue #10, lever e's residual form: the rrt-residual row (the RRT trained
# as a residual on a fixed global term) on the default benchmark (500
# training instances), fp32, beside the global rows of the same group.
# SEEDS=N (default 1) runs seeds 0..N-1 into the same out folder: groups
# already there are read back, the others train (head and backbone first).
# Seed 0's head and backbone retrain bit for bit on the AMD EPYC AVX2 kind,
# seeds 1-2's do not (their kept groups came from another kind), so compare the
# head and backbone logs (times aside) before pairing a row with the kept
# rows of results/table1-500bb-fp32. SETTINGS="full masked" for both
# (default full). Builds its data where missing; resumable: run it again
# and `experiment table1` picks up an interrupted run at its last epoch.
# Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 500
B=target/release/epirank
seeds=${SEEDS:-1}
suffix=""
((seeds == 1)) || suffix=-seeds$seeds
for st in ${SETTINGS:-full}; do
date -u +"%FT%T start $st seeds $seeds (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/t1-500bb-residual --seeds $seeds --settings $st \
    --methods ${METHODS:-global-pretrained,global-trained,rrt-residual} --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-500bb-residual/table1.md runs/t1-500bb-residual/table1-$st$suffix.md
python3 scripts/keep_results.py save runs/t1-500bb-residual results/residual-500
date -u +"%FT%T done $st"
done
