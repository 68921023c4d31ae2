"""Summarise `train rerank` run folders as the README's lever table.

For each run: the validation R@1 of the global ranking, the best reranked
(pure RRT) validation R@1 and its epoch, the best fused validation R@1 and
its epoch and weight — all read from log.jsonl — and the test metrics of the
run's selected model from metrics.json (global, pure, and fused at the
weight chosen on validation). Nothing here chooses anything on test.

Usage: python3 scripts/lever_table.py RUN_DIR[=label] ...
"""
import json
import pathlib
import sys


def row(arg):
    path, _, label = arg.partition("=")
    d = pathlib.Path(path)
    log = [json.loads(l) for l in (d / "log.jsonl").read_text().splitlines() if l.strip()]
    cfg = json.loads((d / "config.json").read_text())
    m = json.loads((d / "metrics.json").read_text()) if (d / "metrics.json").exists() else None
    # The epochs the run selected (state.json; ties broken as the run broke
    # them), else the first best epoch in the log.
    state = json.loads((d / "state.json").read_text()) if (d / "state.json").exists() else {}
    by_epoch = {r["epoch"]: r for r in log}
    pure = by_epoch.get((state.get("best") or {}).get("epoch")) or max(
        log, key=lambda r: (r["val_R@1"], r["val_mAP"]))
    fused = by_epoch.get(((state.get("alt_best") or {}).get("fused") or {}).get("epoch")) or max(
        log, key=lambda r: r["val_fused_R@1"])
    cells = [
        label or d.name,
        f"{len(log)} ({log[-1]['global_step']} steps)",
        f"{log[0]['val_global_R@1']:.1f}",
        f"{pure['val_R@1']:.1f} (ep {pure['epoch'] + 1})",
        f"{fused['val_fused_R@1']:.1f} (ep {fused['epoch'] + 1}, w {fused['val_fused_w']:g})",
        f"{log[-1]['val_pair_loss']:.2f}",
    ]
    if m:
        f = m.get("fused")
        cells += [
            f"{m['global']['R@1']:.1f}",
            f"{m['R@1']:.1f}",
            f"{f['R@1']:.1f} (w {f['w']:g})" if f else "–",
        ]
    else:
        cells += ["–", "–", "–"]
    return "| " + " | ".join(cells) + " |"


print("| run | epochs | val global R@1 | val RRT R@1 (best epoch) | val fused R@1 (best epoch, w) | last val pair loss | test global R@1 | test RRT R@1 | test fused R@1 |")
print("|---|---|---|---|---|---|---|---|---|")
for a in sys.argv[1:]:
    print(row(a))
