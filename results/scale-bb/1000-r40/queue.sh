#!/usr/bin/env bash
# Issue #10: the middle of the steps-at-fixed-data line. The 1,000 point's
# RRT gave -10.7 under the global ranking with 20 epochs and -6.5 with 80
# (results/scale-bb/1000-r80, the 4,000 point's steps); this trains it 40
# epochs (the 2,000 point's steps; the learning rate decays over the 40) to
# show whether the gain per doubling of steps holds or shrinks. Written
# down before the run. Everything else as the 80-epoch control: bf16, seed
# 0, epoch and w chosen on validation. The global rows are copied from
# runs/t1-1000bb-r80 (which repeated the first 1,000 run's validation
# numbers at every epoch) instead of retrained. Resumable while runs/
# survives. Run from anywhere inside the repository.
# Made 2026-12-24 17:21-17:53 on an AVX-512 BF16 EPYC (queue.log): pure RRT
# 84.4 (-8.0 under the global 92.4; -10.7 with 20 epochs, -6.5 with 80),
# fused the global ranking (w 0 on validation); in the README.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/scale_point.sh 1000 full 40 bf16 runs/t1-1000bb-r40 results/scale-bb/1000-r40 runs/t1-1000bb-r80
