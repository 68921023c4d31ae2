#!/usr/bin/env bash
# Diagnostic: two more default-recipe RRTs on seed 0's global model (RRT seeds 1, 2),
# for an ensemble of three with runs/k500/t1's rrt-frozen (seed 0). 500 instances, full, bf16.
set -euo pipefail
cd /work/main
B=target/release/epirank
D=runs/co3d-retrieve-500
G=runs/k500/t1/full/seed-0/global-trained/backbone-run
for s in 1 2; do
  $B train rerank --data $D --global $G --out runs/ens500/r$s --epochs 20 --seed $s --precision bf16
done
echo QUEUE_DONE
