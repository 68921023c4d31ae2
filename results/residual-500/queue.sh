#!/usr/bin/env bash
# Issue #10, lever e's residual form: the rrt-residual row (the RRT trained
# as a residual on a fixed global term) on the default benchmark (500
# training instances), full setting, seed 0, fp32, beside the global rows
# of the same group. Builds its data where missing; resumable: run it again
# and `experiment table1` picks up an interrupted run at its last epoch.
# Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 500
B=target/release/epirank
for st in ${SETTINGS:-full}; do
date -u +"%FT%T start $st"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/t1-500bb-residual --seeds 1 --settings $st \
    --methods ${METHODS:-global-pretrained,global-trained,rrt-residual} --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-500bb-residual/table1.md runs/t1-500bb-residual/table1-$st.md
python3 scripts/keep_results.py save runs/t1-500bb-residual results/residual-500
date -u +"%FT%T done $st"
done
