#!/usr/bin/env bash
# Zero-shot evaluation (paper Table 3): a reranker trained on one dataset,
# tested on another's test split — its global ranking, the pure RRT and the
# fused score, each through `index` → `search` → `eval`, all under OUT
# (the index is resumable; finished evaluations are kept).
#   bash scripts/zero_shot.sh MODEL FUSION_W TEST_MANIFEST OUT [RERANK_K]
# MODEL: a `train rerank` model.safetensors (or a shipped reranker);
# FUSION_W: the w its validation chose for the fused score (its run's
# metrics.json "fused.w"), never one picked on the test split.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 4 ]; then
  sed -n '2,9p' "$0" >&2
  exit 2
fi
model=$1 w=$2 test=$3 out=$4 k=${5:-10}
B=target/release/epirank
[ -x "$B" ] || { echo "error: build first: cargo build --release -p epirank" >&2; exit 1; }
[ -f "$model" ] || { echo "error: $model: no such model" >&2; exit 1; }
[ -f "$test" ] || { echo "error: $test: no such manifest" >&2; exit 1; }
mkdir -p "$out"
"$B" index --manifest "$test" --model "$model" --out "$out/index" >/dev/null
for mode in global logit fused; do
  [ -f "$out/eval-$mode/metrics.json" ] && continue
  case $mode in
    global) extra=() ;;
    logit) extra=(--rerank "$model" --rerank-k "$k" --score logit) ;;
    fused) extra=(--rerank "$model" --rerank-k "$k" --score fused --fusion-w "$w") ;;
  esac
  "$B" search --index "$out/index" --queries "$test" --k 100 "${extra[@]}" --out "$out/$mode.jsonl" >/dev/null
  "$B" eval --manifest "$test" --ranking "$out/$mode.jsonl" --out "$out/eval-$mode" >/dev/null
done
python3 - "$out" "$model" "$test" <<'PY'
import json, sys
out, model, test = sys.argv[1:]
m = {k: json.load(open(f"{out}/eval-{k}/metrics.json")) for k in ("global", "logit", "fused")}
print(f"zero-shot {model} on {test}")
print("| ranking | R@1 | mAP |\n|---|---|---|")
for k, name in (("global", "global"), ("logit", "RRT"), ("fused", "fused")):
    print(f"| {name} | {m[k]['R@1']:.1f} | {m[k]['mAP']:.1f} |")
PY
