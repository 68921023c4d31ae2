#!/bin/bash
# Add the Max-Epipolar row to the fp32 lever-d Table 1, on the groups whose
# trained backbones are still on this machine (seeds 1 and 2; seed 0's were
# trained on another machine and only their metrics are kept). Kept rows
# are read back, only rrt-maxepi (λ swept on val) trains. Full setting first.
set -e
cd "$(dirname "$0")/../.."
B=target/release/epirank-queue
for st in full masked; do
  $B experiment table1 --data runs/co3d-retrieve-500 --out runs/table1-500bb-fp32 --seeds 2 --first-seed 1 --settings $st \
      --methods global-pretrained,global-trained,rrt-frozen,rrt-fused,rrt-epi,rrt-maxepi,rrt-fused-epi \
      --rrt-epochs 20 --precision fp32 --train-backbone true
  cp runs/table1-500bb-fp32/table1.md runs/table1-500bb-fp32/table1-maxepi-s12-$st.md
done
