#!/usr/bin/env bash
# Issue #10, lever b's other half: more views per training sequence instead
# of more instances. The default's 500 training instances with 10 views
# each (the five standard ones ≈72° apart plus the frames nearest 36°,
# 108°, …; `dataset co3d-retrieve --train-views 10`), the test split and
# the validation instances' five views unchanged. Its fit images (4,500)
# and so its steps per epoch equal the 1,000-instance point's: against
# that point (pure RRT -10.7, fused 0.0, global 92.4) it weighs views
# against instances at equal steps; against the 500 point (seed 0 of the
# bf16 Table 1: pure -16.5, fused 0.0) what doubling the views gives.
# Everything else as the scaling points: full, seed 0, bf16, 20 RRT
# epochs, epoch and w chosen on validation. Written down before the run.
# Resumable while runs/ survives. Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/scale_point.sh 500v10 full 20 bf16 runs/t1-500v10bb results/scale-bb/500v10
