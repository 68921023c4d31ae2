#!/usr/bin/env bash
# The heap allocator setting (crates/epirank/src/alloc.rs) against glibc's
# defaults, back to back on this machine: a Lite0 training step in plain
# PyTorch (benches/alloc_probe.py) and epirank's frozen-RRT training step
# (`bench rrt-step`, EPIRANK_MALLOC=glibc for the defaults).
#   bash benches/alloc.sh [threads]
# Needs `bash scripts/setup.sh` and `cargo build --release -p epirank`.
set -euo pipefail
cd "$(dirname "$0")/.."
threads=${1:-2}
.venv/bin/python benches/alloc_probe.py --threads "$threads"
glibc=$(EPIRANK_MALLOC=glibc target/release/epirank bench rrt-step --threads "$threads" --device cpu --json)
heap=$(target/release/epirank bench rrt-step --threads "$threads" --device cpu --json)
echo "$glibc"
echo "$heap"
python3 - "$glibc" "$heap" <<'PY'
import json, sys
a, b = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"epirank rrt-step batch {a['batch']}, {a['threads']} threads: glibc defaults {a['ms']:.1f} ms, heap {b['ms']:.1f} ms: {a['ms'] / b['ms']:.2f}x faster")
PY
