#!/usr/bin/env bash
# Lever: dropout in the RRT's encoder layers (train rerank --dropout P; preset 0),
# 500 training instances, full, seed 0's global model, RRT seed 0, bf16.
set -euo pipefail
cd /work/main
B=target/release/epirank
D=runs/co3d-retrieve-500
G=runs/k500/t1/full/seed-0/global-trained/backbone-run
for p in 0.1 0.3; do
  $B train rerank --data $D --global $G --out runs/drop500/p$p --epochs 20 --dropout $p --precision bf16
done
echo QUEUE_DONE
