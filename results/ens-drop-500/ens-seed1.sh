#!/usr/bin/env bash
# Diagnostic, seed 1 of the ensemble: two more preset RRTs on seed 1's global model
# (RRT seeds 11, 12; the table's seed-1 rrt-frozen run used RRT seed 1). 500, full, bf16.
set -euo pipefail
cd /work/main
until grep -q QUEUE_DONE runs/drop500/queue.log; do sleep 20; done
B=target/release/epirank
D=runs/co3d-retrieve-500
G=runs/k500/t1-s1/full/seed-1/global-trained/backbone-run
for s in 11 12; do
  $B train rerank --data $D --global $G --out runs/ens500/s1-r$s --epochs 20 --seed $s --precision bf16
done
target/release/examples/ensemble $D runs/cache $G/model.safetensors \
    runs/k500/t1-s1/full/seed-1/rrt-frozen/run/model.safetensors \
    runs/ens500/s1-r11/model.safetensors runs/ens500/s1-r12/model.safetensors > runs/ens500/seed1-pure.md
echo QUEUE_DONE
