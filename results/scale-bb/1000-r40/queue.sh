#!/usr/bin/env bash
# Issue #10: the middle of the steps-at-fixed-data line. The 1,000 point's
# RRT gave -10.7 under the global ranking with 20 epochs and -6.5 with 80
# (results/scale-bb/1000-r80, the 4,000 point's steps); this trains it 40
# epochs (the 2,000 point's steps; the learning rate decays over the 40) to
# show whether the gain per doubling of steps holds or shrinks. Written
# down before the run. Everything else as the 80-epoch control: bf16, seed
# 0, epoch and w chosen on validation.
#
# The global rows are not retrained: they are copied from runs/t1-1000bb-r80
# (which repeated the first 1,000 run's validation numbers at every epoch),
# and the copy's backbone run has its recorded init path rewritten to the
# copy's (its sha256 unchanged). Resumable while runs/ survives. Run from
# anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
bash scripts/bench_data.sh 1000
B=target/release/epirank
src=runs/t1-1000bb-r80/full/seed-0
dst=runs/t1-1000bb-r40/full/seed-0
if [ ! -d "$dst" ]; then
    if [ ! -f "$src/global-trained/metrics.json" ]; then
        echo "error: $src/global-trained is not finished; run results/scale-bb/1000-r80/queue.sh first" >&2
        exit 1
    fi
    rm -rf "$dst.part"
    mkdir -p "$dst.part"
    cp -r "$src/global-pretrained" "$src/global-trained" "$dst.part/"
    sed -i 's#"runs/t1-1000bb-r80/full/#"runs/t1-1000bb-r40/full/#' "$dst.part/global-trained/backbone-run/config.json"
    mv "$dst.part" "$dst"
fi
date -u +"%FT%T start full, 40 RRT epochs (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data runs/co3d-retrieve-1000 --out runs/t1-1000bb-r40 --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 40 --precision bf16 --train-backbone true
python3 scripts/keep_results.py save runs/t1-1000bb-r40 results/scale-bb/1000-r40
date -u +"%FT%T done full, 40 RRT epochs"
