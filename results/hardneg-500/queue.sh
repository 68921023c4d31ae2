#!/usr/bin/env bash
# Lever: harder negatives for the RRT (train rerank --hard-negatives K; the
# preset's K is 100), 500 training instances, full, seed 0, bf16.
set -euo pipefail
cd /work/main
B=target/release/epirank
D=runs/co3d-retrieve-500
O=runs/k500
$B experiment table1 --data $D --out $O/t1 --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16
G=$O/t1/full/seed-0/global-trained/backbone-run
R=$O/t1/full/seed-0/rrt-frozen/run
python3 scripts/near_duplicates.py $O/t1/full/seed-0 runs/synth/synth.json
for k in 10 30; do
  $B train rerank --data $D --global $G --out $O/k$k --epochs 20 --hard-negatives $k --precision bf16
done
target/release/examples/val_gallery $D runs/cache $G/model.safetensors \
    $R/model.safetensors $R/model-fused.safetensors \
    $O/k10/model.safetensors $O/k10/model-fused.safetensors \
    $O/k30/model.safetensors $O/k30/model-fused.safetensors --near-duplicates
echo QUEUE_DONE
