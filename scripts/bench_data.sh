#!/usr/bin/env bash
# Builds, where missing, the benchmark data the experiment queues under
# results/ train on: runs/co3d-retrieve (the default benchmark, 200 training
# instances) and, for each N given, runs/co3d-retrieve-N — N training
# instances (N/10 per category) drawn from one 220-per-category generation,
# with the test split byte for byte the default benchmark's (README, "Data
# scaling with the test split fixed"). Deterministic: the same files on
# every machine. Usage: scripts/bench_data.sh [N ...] (N in 10..2000, a
# multiple of 10); run from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
for n in "$@"; do
  if ! [[ $n =~ ^[0-9]+$ ]] || ((n % 10 || n < 10 || n > 2000)); then
    echo "scripts/bench_data.sh: $n is not a training-set size: give a multiple of 10 from 10 to 2000 (N/10 instances per category, of the 200 per category the generation keeps beside the test split)" >&2
    exit 2
  fi
done
B=target/release/epirank
[ -x $B ] || cargo build --release -p epirank
[ -f runs/co3d-retrieve/test.jsonl ] || {
  [ -d runs/synth ] || $B synth --out runs/synth
  $B dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve
}
for n in "$@"; do
  [ -f runs/co3d-retrieve-$n/train.jsonl ] && continue
  [ -d runs/synth220 ] || $B synth --out runs/synth220 --instances-per-category 220
  $B dataset co3d-retrieve --co3d-root runs/synth220 --out runs/co3d-retrieve-$n \
      --test-from runs/co3d-retrieve/test.jsonl --train-per-category $((n / 10))
done
