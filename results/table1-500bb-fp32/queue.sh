#!/bin/bash
# Lever-d Table 1 (trained backbone) in fp32, for machines without native bf16.
# Seed by seed, setting by setting; experiment table1 reads finished rows back.
set -e
cd "$(dirname "$0")/../.."  # the repository root, from runs/ or results/
B=target/release/epirank
for s in 1 2 3; do for st in full masked; do
  $B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb-fp32 --seeds $s --settings $st \
      --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-epi,rrt-fused-epi \
      --rrt-epochs 20 --precision fp32 --train-backbone true
  cp runs/table1-500bb-fp32/table1.md runs/table1-500bb-fp32/table1-s$s-$st.md 2>/dev/null || true
done; done
