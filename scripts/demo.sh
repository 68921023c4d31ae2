#!/usr/bin/env bash
# The main job: `epirank demo` on a fresh machine. Installs what is missing
# (scripts/setup.sh), builds the release binary, then generates a small
# synthetic CO3D-Retrieve benchmark, extracts frozen EfficientNet-Lite0
# features once, trains the global head and an RRT without and with the
# Epipolar Loss on them, evaluates each row, and prints the table. Also
# draws the epipolar guides of examples/pair.json. Re-running reuses what
# is done.
#
# Usage: bash scripts/demo.sh [--out runs/demo] [other `epirank demo` options]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release -q -p epirank
target/release/epirank demo "$@"
out=runs/demo
for ((i = 1; i <= $#; i++)); do
  if [ "${!i}" = "--out" ]; then j=$((i + 1)); out="${!j}"; fi
done
target/release/epirank geometry guide --cameras examples/pair.json --grid 7 --out "$out/guide.png" | head -1
echo "epipolar guides of examples/pair.json: $out/guide.png"
