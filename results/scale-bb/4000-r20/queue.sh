#!/usr/bin/env bash
# Issue #10: the schedule-length lever at the full setting's 4,000-instance
# point. That point's RRT trained 10 epochs (the 2,000 point's number of
# steps) and its validation R@1 was still rising at the last one (78.55 ->
# 79.1); this reruns the rrt-frozen / rrt-fused rows with 20 epochs (twice
# the steps; the learning rate decays over the 20) on the same frozen
# backbone, seed 0, bf16, everything chosen on validation as before.
# Decided while it ran (after epoch 2, before any test number): the scaling
# plot's 4,000 point is this run (20 RRT epochs, as at 200-2,000) and the
# 10-epoch run stays a table row.
# Made 2026-12-24 13:23-14:36 on an AVX-512 BF16 EPYC (queue.log): pure RRT
# 94.3 against global 95.6 (-1.3; -2.3 with 10 epochs), fused 95.8 (+0.2),
# validation still rising at epoch 20; in the README.
#
# The global rows are not retrained: they are copied from runs/t1-4000bb
# (made by results/scale-bb/4000/queue.sh, which reproduced its lost first
# try's validation numbers at every epoch, so retraining would give the same
# backbone and cost 75 min). The copy's backbone run records its init by
# path, so that path is rewritten to the copy's; its sha256 is unchanged.
# Resumable: run it again and `experiment table1` picks up at the last
# epoch (while runs/ survives). Run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
src=runs/t1-4000bb/full/seed-0
dst=runs/t1-4000bb-r20/full/seed-0
if [ ! -d "$dst" ]; then
    if [ ! -f "$src/global-trained/metrics.json" ]; then
        echo "error: $src/global-trained is not finished; run results/scale-bb/4000/queue.sh first" >&2
        exit 1
    fi
    rm -rf "$dst.part"
    mkdir -p "$dst.part"
    cp -r "$src/global-pretrained" "$src/global-trained" "$dst.part/"
    sed -i 's#"runs/t1-4000bb/full/#"runs/t1-4000bb-r20/full/#' "$dst.part/global-trained/backbone-run/config.json"
    mv "$dst.part" "$dst"
fi
date -u +"%FT%T start full, 20 RRT epochs (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-4000 --out runs/t1-4000bb-r20 --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16 --train-backbone true
python3 scripts/keep_results.py save runs/t1-4000bb-r20 results/scale-bb/4000-r20
date -u +"%FT%T done full, 20 RRT epochs"
