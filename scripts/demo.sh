#!/usr/bin/env bash
# The main job, until the training demo lands: generate a small synthetic
# CO3D-Retrieve benchmark, build its manifests, extract frozen ImageNet
# (EfficientNet-Lite0) descriptors, evaluate them, and draw the epipolar
# guides of a camera pair. Re-running reuses what is done.
#
# Usage: bash scripts/demo.sh [OUT]   (default OUT: runs/quickstart)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/quickstart}"
bash scripts/setup.sh
cargo build --release -q -p epirank
epirank() { target/release/epirank "$@"; }

echo "== 1/5 synthetic benchmark (CO3Dv2 layout) → $OUT/synth"
epirank synth --out "$OUT/synth" --instances-per-category 10
echo "== 2/5 camera check: point clouds projected through the CO3D viewpoints land on the masks"
epirank synth check "$OUT/synth" | tail -1
echo "== 3/5 CO3D-Retrieve manifests → $OUT/retrieve"
epirank dataset co3d-retrieve --co3d-root "$OUT/synth" --out "$OUT/retrieve"
echo "== 4/5 frozen ImageNet descriptors of the test split, and their retrieval metrics"
epirank extract --manifest "$OUT/retrieve/test.jsonl" --out "$OUT/retrieve/test_pretrained.safetensors"
epirank eval --manifest "$OUT/retrieve/test.jsonl" --store "$OUT/retrieve/test_pretrained.safetensors" --out "$OUT/eval_pretrained" --force
echo "== 5/5 epipolar guides of examples/pair.json → $OUT/guide.png"
epirank geometry guide --cameras examples/pair.json --grid 7 --out "$OUT/guide.png" | head -1
echo "done: results in $OUT (metrics: $OUT/eval_pretrained/metrics.json)"
