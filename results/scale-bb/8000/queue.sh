#!/usr/bin/env bash
# Issue #10: the 8,000-instance point of the trained-backbone scaling curve in
# the full setting, the test of where the five-point least squares put the
# pure RRT's crossing of the global ranking (~4,800 instances with the 4,000
# point's 20-epoch RRT, README). As the 200-4,000 points: bf16, seed 0, the
# preset's 10 backbone epochs, 20 RRT epochs; data from scripts/bench_data.sh
# 8000 (an 820-per-category generation, the test split the default
# benchmark's). About 5 hours on 2 cores (the 4,000 point's 2.4 doubled):
# more than a session. Resumable: run it again and `experiment table1` picks
# up the interrupted run at its last finished epoch (while runs/ survives).
# Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/scale_point.sh 8000 full 20 bf16 runs/t1-8000bb results/scale-bb/8000
