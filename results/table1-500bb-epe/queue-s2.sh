#!/usr/bin/env bash
# Seed 2 of the finetune / EPE group on the default recipe (issue #10), on a
# machine with native bf16 (AVX-512 BF16), as seed 1 was: the data where
# missing, seeds 0-1 restored from results/ (read back, not retrained), seed 2
# full then masked, then one read-back invocation that writes the three-seed
# table, and the record kept under results/. Every row is resumable.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
M=global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-finetune,rrt-epe-oracle,rrt-epe
bash scripts/bench_data.sh 500
python3 scripts/keep_results.py restore results/table1-500bb-epe runs/table1-500bb
for s in full masked; do
  date -u +"%FT%T start $s seed 2"
  $B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --first-seed 2 --settings $s \
      --methods $M --rrt-epochs 20 --precision bf16 --train-backbone true
  cp runs/table1-500bb/table1.md runs/table1-500bb/table1-seed2-$s.md
  date -u +"%FT%T done $s seed 2"
done
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 3 --settings full,masked \
    --methods $M --rrt-epochs 20 --precision bf16 --train-backbone true
cp runs/table1-500bb/table1.md runs/table1-500bb/table1-3seeds.md
python3 scripts/keep_results.py save runs/table1-500bb results/table1-500bb-epe
date -u +"%FT%T done (3 seeds)"
