"""Validation and test R@1 of `experiment table1` row groups, side by side.

For each group folder (`<table1 out>/<setting>/seed-N`): the validation R@1
of the selected epoch of the global head and, where it trained, of the
backbone after it (`global-trained/{run,backbone-run}/log.jsonl`), of
`rrt-frozen`'s pure selection and of its fused selection with the weight
chosen there (`rrt-frozen/run/log.jsonl`, epochs from `state.json`), then
the test R@1 of the `global-trained`, `rrt-frozen` and `rrt-fused` rows
(`metrics.json`). Nothing here chooses anything: the epochs and weights are
the ones the runs selected on validation.

Usage: python3 scripts/table1_val.py GROUP[=label] ...
"""
import json
import pathlib
import sys


def log(run):
    return {r["epoch"]: r for r in map(json.loads, (run / "log.jsonl").read_text().splitlines())}


def state(run):
    return json.loads((run / "state.json").read_text())


def selected(run, key=None):
    """The log line of the epoch `run` selected (its fused one with `key`)."""
    s = state(run)
    best = (s.get("alt_best") or {}).get(key) if key else s.get("best")
    return log(run)[best["epoch"]] if best else None


def test_r1(group, method):
    p = group / method / "metrics.json"
    return json.loads(p.read_text())["R@1"] if p.exists() else None


def cell(v):
    return "–" if v is None else f"{v:.1f}"


def row(arg):
    path, _, label = arg.partition("=")
    g = pathlib.Path(path)
    head = selected(g / "global-trained/run")
    bb_run = g / "global-trained/backbone-run"
    bb = selected(bb_run) if (bb_run / "state.json").exists() else None
    rrt_run = g / "rrt-frozen/run"
    pure = fused = None
    if (rrt_run / "state.json").exists():
        pure, fused = selected(rrt_run), selected(rrt_run, "fused")
    cells = [
        label or f"{g.parent.name} {g.name}",
        cell(head and head["val_R@1"]),
        cell(bb and bb["val_R@1"]),
        cell(pure and pure["val_R@1"]),
        "–" if fused is None else f"{fused['val_fused_R@1']:.1f} (w {fused['val_fused_w']:g})",
        cell(test_r1(g, "global-trained")),
        cell(test_r1(g, "rrt-frozen")),
        cell(test_r1(g, "rrt-fused")),
    ]
    return "| " + " | ".join(cells) + " |"


print("| group | val: head R@1 | val: backbone R@1 | val: RRT R@1 | val: fused R@1 (w) | test: global-trained | test: rrt-frozen | test: rrt-fused |")
print("|---|---|---|---|---|---|---|---|")
for a in sys.argv[1:]:
    print(row(a))
