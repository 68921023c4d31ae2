#!/usr/bin/env bash
# Issue #13's ratios: each epirank hot path against its reference on this
# machine, the two run back to back and alternated REPS times (the medians
# are compared, so a noisy neighbour hits both sides alike). Prints a
# markdown table per part.
#
#   bash benches/perf.sh [all|rerank|knn|extract|step] [reps] [threads]
#
# rerank:  `epirank bench rerank` (fp32, bf16) against benches/rerank_pytorch.py
#          (fp32, bf16 autocast; official and fast attention), 100 pairs,
#          and the GEMM peak of each precision (`epirank bench gemm`).
# knn:     `epirank bench knn --exact-only` (100k × 128, 200 queries, top 100)
#          against faiss-cpu IndexFlatIP on the very same data (benches/knn_faiss.py),
#          with the agreement of the results.
# extract: `epirank extract --model pretrained` (fused backbone, and the plain
#          eval forward with EPIRANK_EXTRACT_PLAIN=1) against
#          benches/extract_pytorch.py on the first 300 images of
#          runs/co3d-retrieve/test.jsonl (end to end; `epirank bench extract`
#          times the two epirank paths alone).
# step:    one frozen-RRT training step, fp32 and bf16 (benches/rrt_step.sh).
#
# bf16 rows run only where the CPU computes bf16 natively (avx512_bf16 or
# amx_bf16 in /proc/cpuinfo, the check of epirank-model's precision.rs):
# libtorch's emulation elsewhere takes minutes per reference call and
# measures nothing a user would run. PERF_PRECISIONS="fp32 bf16" forces both.
#
# Needs `bash scripts/setup.sh` and `cargo build --release -p epirank`;
# installs faiss-cpu into .venv when missing (knn).
set -euo pipefail
cd "$(dirname "$0")/.."
# Both sides on glibc's default allocator, so that the ratios compare the
# kernels: epirank's heap setting (crates/epirank/src/alloc.rs) has its own
# measurement, benches/alloc.sh.
export EPIRANK_MALLOC=glibc
what=${1:-all}
reps=${2:-3}
threads=${3:-2}
B=target/release/epirank
PY=.venv/bin/python
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
lscpu | sed -n 's/^Model name: *//p' | head -1 | sed 's/^/machine: /'
echo "threads: $threads, reps: $reps, torch $($PY -c 'import torch; print(torch.__version__)')"
if [[ -n ${PERF_PRECISIONS:-} ]]; then
  read -r -a precs <<< "$PERF_PRECISIONS"
elif grep -qwE 'avx512_bf16|amx_bf16' /proc/cpuinfo; then
  precs=(fp32 bf16)
else
  precs=(fp32)
  echo "no native bf16 on this CPU: bf16 rows skipped (PERF_PRECISIONS=\"fp32 bf16\" measures libtorch's emulation)"
fi

if [[ $what == all || $what == rerank ]]; then
  : > "$tmp/rerank.jsonl"
  for ((r = 0; r < reps; r++)); do
    for p in "${precs[@]}"; do
      $B bench rerank --pairs 100 --precision $p --threads "$threads" --device cpu --json >> "$tmp/rerank.jsonl"
      for a in official fast; do
        $PY benches/rerank_pytorch.py --pairs 100 --precision $p --attention $a --threads "$threads" >> "$tmp/rerank.jsonl"
      done
    done
  done
  for p in "${precs[@]}"; do
    $B bench gemm --precision $p --threads "$threads" --device cpu --json >> "$tmp/rerank.jsonl"
  done
  python3 - "$tmp/rerank.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
def ms(impl, p, att=None):
    return statistics.median(r["ms"] for r in rows if r["bench"] == "rerank" and r["impl"] == impl
                             and r["precision"] == p and r.get("attention") == att)
peak = {r["precision"]: r["gflops"] for r in rows if r["bench"] == "gemm"}
has16 = "bf16" in peak
flop = 423.936e6 * 100
print("\n| RRT, 100 pairs | ms | GFLOP/s | of its GEMM peak |")
print("|---|---|---|---|")
for label, impl, p, att in [("PyTorch fp32 (official MHA)", "pytorch", "fp32", "official"),
                            ("PyTorch fp32 (fast MHA)", "pytorch", "fp32", "fast"),
                            ("PyTorch bf16 autocast (official MHA)", "pytorch", "bf16", "official"),
                            ("PyTorch bf16 autocast (fast MHA)", "pytorch", "bf16", "fast"),
                            ("epirank fp32", "epirank", "fp32", None),
                            ("epirank bf16", "epirank", "bf16", None)]:
    if p not in peak:
        continue
    m = ms(impl, p, att)
    g = flop / m / 1e6
    print(f"| {label} | {m:.1f} | {g:.0f} | {100 * g / peak[p]:.0f} % of {peak[p]:.0f} |")
e32 = ms("epirank", "fp32")
for att in ["official", "fast"]:
    p32 = ms("pytorch", "fp32", att)
    line = f"\nagainst PyTorch ({att} MHA): epirank fp32 / PyTorch fp32 = {e32 / p32:.2f}x"
    if has16:
        e16, p16 = ms("epirank", "bf16"), ms("pytorch", "bf16", att)
        line += (f", epirank bf16 / PyTorch fp32 = {e16 / p32:.2f}x (goal <= 0.5), "
                 f"epirank bf16 / PyTorch bf16 autocast = {e16 / p16:.2f}x (goal <= 1.0)")
    print(line)
PY
fi

if [[ $what == all || $what == knn ]]; then
  if ! $PY -c 'import faiss' 2>/dev/null; then
    $PY -m pip install --quiet --disable-pip-version-check "faiss-cpu==1.16.1"
  fi
  : > "$tmp/knn.jsonl"
  for ((r = 0; r < reps; r++)); do
    $B bench knn --n 100000 --queries 200 --k 100 --threads "$threads" --exact-only --save "$tmp/knn" --json >> "$tmp/knn.jsonl"
    $PY benches/knn_faiss.py "$tmp/knn" --threads "$threads" >> "$tmp/knn.jsonl"
  done
  python3 - "$tmp/knn.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
ours = statistics.median(r["exact_batch_ms"] for r in rows if "impl" not in r)
fa = [r for r in rows if r.get("impl") == "faiss"]
theirs = statistics.median(r["exact_batch_ms"] for r in fa)
print(f"\n| exact top 100, 200 queries × 100k × 128 | ms (all queries) |")
print("|---|---|")
print(f"| faiss {fa[0]['faiss']} IndexFlatIP | {theirs:.1f} |")
print(f"| epirank (search's exact path) | {ours:.1f} |")
print(f"\nfaiss / epirank time = {theirs / ours:.2f}x speed (goal >= 1.0); same top-100 set "
      f"{100 * min(r['same_set'] for r in fa):.1f} %, same order {100 * min(r['same_order'] for r in fa):.1f} % of queries")
PY
fi

if [[ $what == all || $what == extract ]]; then
  m=runs/co3d-retrieve/test.jsonl
  [ -f "$m" ] || { echo "extract: $m missing (epirank synth --out runs/synth && epirank dataset co3d-retrieve --co3d-root runs/synth --out runs/co3d-retrieve)"; exit 1; }
  mkdir -p "$tmp/ex"
  head -300 "$m" > "$tmp/ex/test.jsonl"
  root=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['root'])" "$(dirname "$m")/dataset.json" 2>/dev/null || dirname "$m")
  echo "{\"root\": \"$(cd "$root" && pwd)\"}" > "$tmp/ex/dataset.json"
  : > "$tmp/extract.txt"
  for ((r = 0; r < reps; r++)); do
    for path in fused plain; do
      rm -rf "$tmp/ex/$path"*
      plain=0; [ $path = plain ] && plain=1
      EPIRANK_EXTRACT_PLAIN=$plain $B extract --manifest "$tmp/ex/test.jsonl" --out "$tmp/ex/$path" --threads "$threads" --device cpu 2>/dev/null \
        | grep -o '[0-9.]* images/s' | sed "s/^/$path /" >> "$tmp/extract.txt"
    done
    $PY benches/extract_pytorch.py --manifest "$tmp/ex/test.jsonl" --threads "$threads" \
      | grep -o '[0-9.]* images/s' | sed "s/^/pytorch /" >> "$tmp/extract.txt"
  done
  diff=$($PY - "$tmp/ex/fused" "$tmp/ex/plain" <<'PY'
import sys
from safetensors.numpy import load_file
a, b = (load_file(p) for p in sys.argv[1:])
print(max(float(abs(a[k] - b[k]).max()) for k in a))
PY
)
  python3 - "$tmp/extract.txt" "$diff" <<'PY'
import statistics, sys
v = {}
for l in open(sys.argv[1]):
    k, x, _ = l.split()
    v.setdefault(k, []).append(float(x))
f, p, t = (statistics.median(v[k]) for k in ["fused", "plain", "pytorch"])
print(f"\n| extract, 300 images end to end | images/s |")
print("|---|---|")
print(f"| PyTorch reference (benches/extract_pytorch.py) | {t:.1f} |")
print(f"| epirank, plain eval forward (EPIRANK_EXTRACT_PLAIN=1, the previous path) | {p:.1f} |")
print(f"| epirank, fused backbone (default) | {f:.1f} |")
print(f"\nfused / plain = {f / p:.2f}x (goal >= 1.5), fused / PyTorch = {f / t:.2f}x; "
      f"largest descriptor difference fused vs plain {float(sys.argv[2]):.2e} (goal <= 1e-4)")
PY
fi

if [[ $what == all || $what == step ]]; then
  : > "$tmp/step.jsonl"
  for ((r = 0; r < reps; r++)); do
    for prec in "${precs[@]}"; do
      bash benches/rrt_step.sh 16 "$threads" "$prec" | grep '^{' >> "$tmp/step.jsonl"
    done
  done
  python3 - "$tmp/step.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
med = lambda impl, prec: statistics.median(r["ms"] for r in rows if r["impl"] == impl and r["precision"] == prec)
print()
precs = [p for p in ("fp32", "bf16") if any(r["precision"] == p for r in rows)]
for prec in precs:
    e, p = med("epirank", prec), med("pytorch", prec)
    ref = "PyTorch" if prec == "fp32" else "PyTorch bf16 autocast"
    print(f"frozen-RRT training step, batch 16 (32 pairs), {prec}: epirank {e:.1f} ms, {ref} {p:.1f} ms, ratio {e / p:.2f}x (goal <= 1.0)")
if "bf16" in precs:
    print(f"epirank bf16 / fp32: {med('epirank', 'bf16') / med('epirank', 'fp32'):.2f}x")
PY
fi
