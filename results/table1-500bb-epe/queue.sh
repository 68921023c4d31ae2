#!/usr/bin/env bash
# Session 2026-12-21: data, then the default-recipe (lever d, bf16) full seed-0
# group with every Table 1 row, in RUN_ORDER (each row resumable).
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
[ -f runs/co3d-retrieve/test.jsonl ] || { $B synth --out runs/synth && $B dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve; }
[ -f runs/synth220/.done ] || { $B synth --out runs/synth220 --instances-per-category 220 && touch runs/synth220/.done; }
[ -f runs/co3d-retrieve-500/test.jsonl ] || $B dataset co3d-retrieve --co3d-root runs/synth220 --out runs/co3d-retrieve-500 \
    --test-from runs/co3d-retrieve/test.jsonl --train-per-category 50
date -u +"%FT%T start table1"
$B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-finetune,rrt-epe-oracle,rrt-epe,rrt-epi,rrt-fused-epi,rrt-maxepi \
    --rrt-epochs 20 --precision bf16 --train-backbone true
date -u +"%FT%T done"
