#!/usr/bin/env bash
# The bf16 accuracy check of issue #13: the same index, queries and
# reranker searched with the RRT in fp32 and in bf16, once per precision
# with `--score fused` (cos / τ + w · logit, w from the reranker's sidecar);
# the pure RRT ranking is the same search's top reordered by its `logit`
# field. Each ranking is evaluated by `epirank eval`; prints R@1 / mAP per
# precision and score and the largest change of a reranking score.
# bf16 may be the default only where R@1 and mAP move by at most 0.1 point.
#
#   bash benches/precision.sh INDEX MANIFEST RERANKER OUT [rerank_k] [threads]
# e.g. (the default benchmark's test split and the shipped reranker):
#   target/release/epirank index --manifest runs/co3d-retrieve/test.jsonl \
#       --model models/rrt-fused-synth1000.safetensors --out runs/ix-test
#   bash benches/precision.sh runs/ix-test runs/co3d-retrieve/test.jsonl \
#       models/rrt-fused-synth1000.safetensors runs/precision 100
# Needs `bash scripts/setup.sh` and `cargo build --release -p epirank`.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 4 ] || { sed -n 2,14p "$0"; exit 2; }
index=$1 manifest=$2 model=$3 out=$4
rk=${5:-100}
threads=${6:-2}
B=target/release/epirank
mkdir -p "$out"
for p in fp32 bf16; do
  # One search per precision: its `rerank` is the fused score, its `logit`
  # the RRT's raw logit of the same pairs.
  r="$out/fused-$p.jsonl"
  if [ ! -s "$r" ]; then
    $B search --index "$index" --queries "$manifest" --k 999 --rerank-k "$rk" --rerank "$model" \
      --score fused --precision "$p" --threads "$threads" --device cpu --out "$r.tmp" --force | tail -1
    mv "$r.tmp" "$r"
  fi
  # The pure RRT ranking: the reranked top by logit (equal logits in global
  # order, as `search --score logit` orders them), the rest as it was.
  python3 - "$r" "$out/logit-$p.jsonl" <<'PY'
import json, os, sys
with open(sys.argv[1]) as f, open(sys.argv[2] + ".tmp", "w") as g:
    for line in f:
        q = json.loads(line)
        hits = q["ranked"]
        m = sum(h["logit"] is not None for h in hits)
        top = sorted(hits[:m], key=lambda h: -h["global"])
        top.sort(key=lambda h: -h["logit"])
        q["ranked"] = [dict(h, rerank=h["logit"]) for h in top] + hits[m:]
        g.write(json.dumps(q) + "\n")
os.replace(sys.argv[2] + ".tmp", sys.argv[2])
PY
  for score in logit fused; do
    $B eval --manifest "$manifest" --ranking "$out/$score-$p.jsonl" --out "$out/eval-$score-$p" --force > /dev/null
  done
done
python3 - "$out" "$rk" <<'PY'
import json, pathlib, sys
out, rk = pathlib.Path(sys.argv[1]), sys.argv[2]
print(f"| score | R@1 fp32 | R@1 bf16 | Δ | mAP fp32 | mAP bf16 | Δ | max abs Δ score | rank-1 changed |")
print("|---|---|---|---|---|---|---|---|---|")
ok = True
for score in ["logit", "fused"]:
    m = {p: json.loads((out / f"eval-{score}-{p}" / "metrics.json").read_text()) for p in ["fp32", "bf16"]}
    rows = {p: [json.loads(l) for l in open(out / f"{score}-{p}.jsonl")] for p in ["fp32", "bf16"]}
    dmax, changed = 0.0, 0
    for a, b in zip(rows["fp32"], rows["bf16"]):
        assert a["query"] == b["query"]
        sa = {h["path"]: h["rerank"] for h in a["ranked"] if h["rerank"] is not None}
        sb = {h["path"]: h["rerank"] for h in b["ranked"] if h["rerank"] is not None}
        assert sa.keys() == sb.keys()
        dmax = max([dmax] + [abs(sa[k] - sb[k]) for k in sa])
        changed += a["ranked"][0]["path"] != b["ranked"][0]["path"]
    d1 = m["bf16"]["R@1"] - m["fp32"]["R@1"]
    dm = m["bf16"]["mAP"] - m["fp32"]["mAP"]
    ok &= abs(d1) <= 0.1 and abs(dm) <= 0.1
    print(f"| {score} (top {rk}) | {m['fp32']['R@1']:.2f} | {m['bf16']['R@1']:.2f} | {d1:+.2f} | "
          f"{m['fp32']['mAP']:.2f} | {m['bf16']['mAP']:.2f} | {dm:+.2f} | {dmax:.4f} | {changed} / {len(rows['fp32'])} |")
print("bf16 within 0.1 point of fp32 on R@1 and mAP:", "yes" if ok else "NO")
PY
