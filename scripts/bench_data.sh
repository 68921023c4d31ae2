#!/usr/bin/env bash
# Builds, where missing, the benchmark data the experiment queues under
# results/ train on: runs/co3d-retrieve (the default benchmark, 200 training
# instances) and, for each N given, runs/co3d-retrieve-N — N training
# instances (N/10 per category) with the test split byte for byte the
# default benchmark's (README, "Data scaling with the test split fixed").
# N up to 2000 draws from one 220-per-category generation (runs/synth220),
# N from 2010 to 4000 from one 420-per-category generation (runs/synth420),
# N from 4010 to 8000 from one 820-per-category generation (runs/synth820),
# so every size keeps the manifests its runs were trained on when a larger
# generation is added.
# NvK (e.g. 500v10) is N's training instances with K views per training
# sequence instead of five (`dataset co3d-retrieve --train-views K`, K a
# multiple of 5 up to 60; same generation, test split and standard views),
# in runs/co3d-retrieve-NvK.
# Deterministic: the same files on every machine. Usage:
# scripts/bench_data.sh [N|NvK ...] (N in 10..8000, a multiple of 10); run
# from anywhere inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
for size in "$@"; do
  if [[ $size =~ ^[0-9]+v([0-9]+)$ ]] && ((BASH_REMATCH[1] % 5 || BASH_REMATCH[1] < 5 || BASH_REMATCH[1] > 60)); then
    echo "scripts/bench_data.sh: $size asks for ${BASH_REMATCH[1]} views per training sequence: give a multiple of 5 from 5 to 60" >&2
    exit 2
  fi
  n=${size%%v*}
  if ! [[ $size =~ ^[0-9]+(v[0-9]+)?$ ]] || ((n % 10 || n < 10 || n > 8000)); then
    echo "scripts/bench_data.sh: $n is not a training-set size: give a multiple of 10 from 10 to 8000 (N/10 instances per category; the generations keep 200 per category beside the test split up to 2000, 400 up to 4000, 800 above it)" >&2
    exit 2
  fi
done
B=target/release/epirank
[ -x $B ] || cargo build --release -p epirank
[ -f runs/co3d-retrieve/test.jsonl ] || {
  [ -d runs/synth ] || $B synth --out runs/synth
  $B dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve
}
for size in "$@"; do
  [ -f runs/co3d-retrieve-$size/train.jsonl ] && continue
  n=${size%%v*} views=()
  [ "$n" = "$size" ] || views=(--train-views "${size#*v}")
  per=220
  ((n <= 2000)) || per=420
  ((n <= 4000)) || per=820
  [ -d runs/synth$per ] || $B synth --out runs/synth$per --instances-per-category $per
  $B dataset co3d-retrieve --co3d-root runs/synth$per --out runs/co3d-retrieve-$size \
      --test-from runs/co3d-retrieve/test.jsonl --train-per-category $((n / 10)) "${views[@]}"
done
