#!/bin/bash
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
B=target/release/epirank
date -Is
$B experiment table1 --data runs/co3d-retrieve-2000 --out runs/t1-2000bb --seeds 1 --settings full \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs 20 --precision bf16 --train-backbone true
date -Is; echo DONE
