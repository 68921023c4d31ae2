#!/usr/bin/env bash
# Seed 1 of the hard-negative lever: the table's rows (K 100) and K 30, full, bf16.
set -euo pipefail
cd /work/main
B=target/release/epirank
D=runs/co3d-retrieve-500
O=runs/k500
$B experiment table1 --data $D --out $O/t1-s1 --seeds 1 --first-seed 1 --settings full \
    --methods global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16
G=$O/t1-s1/full/seed-1/global-trained/backbone-run
$B train rerank --data $D --global $G --out $O/k30-s1 --seed 1 --epochs 20 --hard-negatives 30 --precision bf16
python3 scripts/near_duplicates.py $O/t1-s1/full/seed-1 runs/synth/synth.json
echo QUEUE_DONE
