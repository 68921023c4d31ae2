#!/usr/bin/env bash
# The same rows as runs/k500/t1 with validation carved by near-duplicate
# family (experiment table1 --val-unit family): 500 instances, full, seed 0, bf16.
set -euo pipefail
cd /work/main
B=target/release/epirank
D=runs/co3d-retrieve-500
O=runs/k500/t1-family
$B experiment table1 --data $D --out $O --seeds 1 --settings full --val-unit family \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16
python3 scripts/near_duplicates.py $O/full/seed-0 runs/synth/synth.json
G=$O/full/seed-0/global-trained/backbone-run
R=$O/full/seed-0/rrt-frozen/run
target/release/examples/val_gallery $D runs/cache $G/model.safetensors \
    $R/model.safetensors $R/model-fused.safetensors --near-duplicates --val-unit family
echo QUEUE_DONE
