#!/usr/bin/env bash
# Issue #10, lever e's residual form: the rrt-residual row (the RRT trained
# as a residual on a fixed global term) on the default benchmark (500
# training instances), full setting, seed 0, fp32, beside the global rows
# of the same group. Builds its data where missing; resumable: run it again
# and `experiment table1` picks up an interrupted run at its last epoch.
# Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
[ -x $B ] || cargo build --release -p epirank
[ -f runs/co3d-retrieve/test.jsonl ] || {
  [ -d runs/synth ] || $B synth --out runs/synth
  $B dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve
}
[ -f runs/co3d-retrieve-500/train.jsonl ] || {
  [ -d runs/synth220 ] || $B synth --out runs/synth220 --instances-per-category 220
  $B dataset co3d-retrieve --co3d-root runs/synth220 --out runs/co3d-retrieve-500 \
      --test-from runs/co3d-retrieve/test.jsonl --train-per-category 50
}
for st in ${SETTINGS:-full}; do
date -u +"%FT%T start $st"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/t1-500bb-residual --seeds 1 --settings $st \
    --methods ${METHODS:-global-pretrained,global-trained,rrt-residual} --rrt-epochs 20 --precision fp32 --train-backbone true
cp runs/t1-500bb-residual/table1.md runs/t1-500bb-residual/table1-$st.md
python3 scripts/keep_results.py save runs/t1-500bb-residual results/residual-500
date -u +"%FT%T done $st"
done
