#!/usr/bin/env bash
# One frozen-RRT training step, epirank against plain PyTorch on the same
# machine and threads, back to back; prints both medians and the ratio.
# precision fp32 (default) or bf16 (epirank's `--precision bf16` against
# PyTorch's CPU bf16 autocast).
#   bash benches/rrt_step.sh [batch] [threads] [precision]
# Needs `bash scripts/setup.sh` and `cargo build --release -p epirank`.
set -euo pipefail
cd "$(dirname "$0")/.."
# Both sides on glibc's default allocator, so that the ratios compare the
# kernels: epirank's heap setting (crates/epirank/src/alloc.rs) has its own
# measurement, benches/alloc.sh.
export EPIRANK_MALLOC=glibc
batch=${1:-16}
threads=${2:-2}
precision=${3:-fp32}
autocast=()
[[ $precision == bf16 ]] && autocast=(--autocast)
ours=$(target/release/epirank bench rrt-step --batch "$batch" --threads "$threads" --precision "$precision" --device cpu --json)
ref=$(.venv/bin/python benches/rrt_step_pytorch.py --batch "$batch" --threads "$threads" "${autocast[@]}")
echo "$ours"
echo "$ref"
python3 - "$ours" "$ref" <<'PY'
import json, sys
a, b = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"rrt-step batch {a['batch']}, {a['precision']}, {a['threads']} threads: epirank {a['ms']:.1f} ms, PyTorch {b['ms']:.1f} ms, ratio {a['ms'] / b['ms']:.2f}x")
PY
