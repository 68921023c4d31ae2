#!/usr/bin/env bash
# Issue #10, more views per training sequence, second point. With 10 views
# (results/scale-bb/500v10, 2026-12-24 18:52-19:22) the 500 instances'
# pure RRT gave 79.6 against the global 90.5 (-10.9; -16.5 with the five
# views, -10.7 at 1,000 instances with five, the same steps), fused 90.5
# (0.0). This trains on 20 of each training sequence's 24 frames: 9,000
# fit images, the 2,000-instance point's (pure -6.7, fused -0.2), so it
# asks whether views keep standing in for instances at four times.
# Everything else as the 10-view point: full, seed 0, bf16, 20 RRT epochs,
# epoch and w chosen on validation (its instances' five standard views).
# Written down before the run. Resumable while runs/ survives. Run from
# anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/scale_point.sh 500v20 full 20 bf16 runs/t1-500v20bb results/scale-bb/500v20
