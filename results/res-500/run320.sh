#!/usr/bin/env bash
# Issue #10, resolution lever on the trained-backbone default: the 500-instance
# point rendered at 320 px (the same scenes), every row at 320 px / 10x10 tokens.
set -euo pipefail
B=target/release/epirank
[ -f runs/co3d-retrieve-500-320/train.jsonl ] || \
  $B dataset co3d-retrieve --co3d-root runs/synth320-220 --out runs/co3d-retrieve-500-320 \
    --test-from runs/co3d-retrieve/test.jsonl --train-per-category 50
# The same images as runs/co3d-retrieve-500 (paths and instances), rendered at 320 px.
for s in train test; do
  python3 -c "import json,sys; f=lambda p: [(r['path'], r['instance'], r['split']) for r in map(json.loads, open(p))]; sys.exit(f(sys.argv[1]) != f(sys.argv[2]))" \
    runs/co3d-retrieve-500/$s.jsonl runs/co3d-retrieve-500-320/$s.jsonl || { echo "$s differs from runs/co3d-retrieve-500" >&2; exit 1; }
done
date -u
time $B experiment table1 --data runs/co3d-retrieve-500-320 --out runs/hr500/t1-320 --image-size 320 --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16
date -u
