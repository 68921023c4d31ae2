#!/usr/bin/env bash
# 2,000-instance data-scaling point of the default recipe (issue #10 item 2b).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
date -Is; echo "commit $(git rev-parse --short HEAD)"
[ -f runs/co3d-retrieve/test.jsonl ] || { $B synth --out runs/synth && $B dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve; }
[ -d runs/synth220 ] || $B synth --out runs/synth220 --instances-per-category 220
[ -f runs/co3d-retrieve-2000/test.jsonl ] || $B dataset co3d-retrieve --co3d-root runs/synth220 --out runs/co3d-retrieve-2000 \
    --test-from runs/co3d-retrieve/test.jsonl --train-per-category 200
sha256sum runs/co3d-retrieve/test.jsonl runs/co3d-retrieve-2000/test.jsonl
date -Is
$B experiment table1 --data runs/co3d-retrieve-2000 --out runs/t1-2000bb --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16 --train-backbone true
date -Is; echo DONE
