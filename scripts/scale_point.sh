#!/usr/bin/env bash
# One point of the trained-backbone scaling curve (README, "Data scaling
# with the trained backbone"): builds its data (scripts/bench_data.sh N),
# runs `experiment table1` for the global-pretrained, global-trained,
# rrt-frozen and rrt-fused rows, one seed, with the backbone trained, and
# keeps the textual record under results/ (scripts/keep_results.py).
#
#   scripts/scale_point.sh N SETTING RRT_EPOCHS PRECISION OUT KEEP [REUSE]
#
#   N           training instances (a size scripts/bench_data.sh takes; 200
#               is the default benchmark, runs/co3d-retrieve; NvK, e.g.
#               500v10, is N instances with K views per training sequence)
#   SETTING     full | masked
#   RRT_EPOCHS  the RRT's epochs (its learning rate decays over them)
#   PRECISION   bf16 | fp32 (the RRT's training precision)
#   OUT         the table1 folder under runs/, e.g. runs/t1-1000bb-r40
#   KEEP        where its record is kept, e.g. results/scale-bb/1000-r40
#   REUSE       optional: a finished table1 folder of the same N, setting
#               and seed whose global rows are copied instead of retrained
#               (the copy's backbone run has its recorded init path
#               rewritten to the copy's; its sha256 is unchanged)
#
# Resumable: run it again and `experiment table1` picks up an interrupted
# run at its last finished epoch (while runs/ survives). Run from anywhere
# inside the repository.
set -euo pipefail
cd "$(git -C "$(dirname "$0")" rev-parse --show-toplevel)"
if (($# < 6 || $# > 7)); then
    echo "usage: scripts/scale_point.sh N SETTING RRT_EPOCHS PRECISION OUT KEEP [REUSE] (the header says what each is)" >&2
    exit 2
fi
n=$1 setting=$2 epochs=$3 precision=$4 out=${5%/} keep=${6%/} reuse=${7:-}
case $setting in full | masked) ;; *)
    echo "scripts/scale_point.sh: SETTING is '$setting': give full or masked" >&2
    exit 2
    ;;
esac
case $precision in bf16 | fp32) ;; *)
    echo "scripts/scale_point.sh: PRECISION is '$precision': give bf16 or fp32" >&2
    exit 2
    ;;
esac
if ! [[ $epochs =~ ^[1-9][0-9]*$ ]]; then
    echo "scripts/scale_point.sh: RRT_EPOCHS is '$epochs': give a positive whole number" >&2
    exit 2
fi
# 200 instances is the default benchmark itself (runs/co3d-retrieve, as the
# curve's 200 point); every other size its own folder with the same test split.
data=runs/co3d-retrieve-$n
[ "$n" = 200 ] && data=runs/co3d-retrieve
reuse=${reuse%/}
src=$reuse/$setting/seed-0
dst=$out/$setting/seed-0
if [ -n "$reuse" ] && [ ! -d "$dst" ]; then
    if [ ! -f "$src/global-trained/metrics.json" ]; then
        echo "scripts/scale_point.sh: $src/global-trained is not finished (no metrics.json): run that point first, or leave REUSE out to train the global rows" >&2
        exit 1
    fi
    # Its global rows must come from this size's data, not another's.
    if ! grep -q "\"train_manifest\": \"$data/train.jsonl\"" "$src/global-trained/backbone-run/config.json"; then
        echo "scripts/scale_point.sh: $src/global-trained/backbone-run/config.json was not trained on $data/train.jsonl (N $n): give a REUSE run of the same size" >&2
        exit 1
    fi
fi
sizes=("$n")
[ "$n" = 200 ] && sizes=()
bash scripts/bench_data.sh "${sizes[@]}"
if [ -n "$reuse" ] && [ ! -d "$dst" ]; then
    rm -rf "$dst.part"
    mkdir -p "$dst.part"
    cp -r "$src/global-pretrained" "$src/global-trained" "$dst.part/"
    sed -i "s#\"$reuse/$setting/#\"$out/$setting/#" "$dst.part/global-trained/backbone-run/config.json"
    mv "$dst.part" "$dst"
fi
B=target/release/epirank
date -u +"%FT%T start $setting, N $n, $epochs RRT epochs, $precision (commit $(git rev-parse --short HEAD))"
$B experiment table1 --data "$data" --out "$out" --seeds 1 --settings "$setting" \
    --methods global-pretrained,global-trained,rrt-frozen,rrt-fused --rrt-epochs "$epochs" \
    --precision "$precision" --train-backbone true
python3 scripts/keep_results.py save "$out" "$keep"
date -u +"%FT%T done $setting, N $n, $epochs RRT epochs"
