#!/usr/bin/env bash
# Issue #10, lever e's residual form, more seeds: the same command as
# queue.sh with --seeds $SEEDS (default 3), into the same out folder, so the
# kept seed-0 groups are read back and seeds 1.. train (head and backbone
# first, then rrt-residual). On the AMD EPYC AVX2 kind the seeds' heads and
# backbones retrain bit for bit, so the rows pair with the kept rows of
# results/table1-500bb-fp32 — compare the head and backbone logs (times
# aside) before pairing. Resumable: run it again and `experiment table1`
# picks up an interrupted run at its last epoch. SETTINGS="full masked" for
# both (default full). Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 500
B=target/release/epirank
for st in ${SETTINGS:-full}; do
date -u +"%FT%T start $st seeds ${SEEDS:-3} (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/t1-500bb-residual --seeds ${SEEDS:-3} --settings $st \
    --methods global-pretrained,global-trained,rrt-residual --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-500bb-residual/table1.md runs/t1-500bb-residual/table1-$st-seeds${SEEDS:-3}.md
python3 scripts/keep_results.py save runs/t1-500bb-residual results/residual-500
date -u +"%FT%T done $st"
done
