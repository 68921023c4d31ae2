#!/usr/bin/env python3
"""Where a Table 1 group's test R@1 is lost: on queries whose instance has a
near-duplicate in the test gallery, or on the rest.

`epirank synth` makes some instances near-duplicates of another (the same
shape and scene, one decal or colour changed; `near_duplicates` in its
synth.json). This splits each row's test queries by whether their
instance's near-duplicate source or copy is among the test instances, and
prints R@1 (and mAP) of each row on both parts, from the rows' ranks.json
(`experiment table1` writes one per row).

    python3 scripts/near_duplicates.py GROUP [SYNTH_JSON]

GROUP is a row group, e.g. runs/t1-8000bb/full/seed-0; SYNTH_JSON the
generation the test split was rendered in (default runs/synth/synth.json,
the default benchmark's: every scaling point's test split is that one).
Standard library only.
"""
import json
import os
import sys


def fail(msg):
    sys.exit(f"scripts/near_duplicates.py: {msg}")


def load_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        fail(f"{path}: {e.strerror}")
    except json.JSONDecodeError as e:
        fail(f"{path}: not JSON ({e})")


def average_precision(ranks):
    """AP of one query from its positives' 1-based ranks (ascending)."""
    if not ranks:
        return 0.0
    return sum((k + 1) / r for k, r in enumerate(ranks)) / len(ranks)


def main():
    args = sys.argv[1:]
    if len(args) not in (1, 2):
        fail("usage: near_duplicates.py GROUP [SYNTH_JSON]")
    group = args[0]
    synth = load_json(args[1] if len(args) > 1 else "runs/synth/synth.json")
    rows = sorted(
        d for d in os.listdir(group) if os.path.isfile(os.path.join(group, d, "ranks.json"))
    )
    if not rows:
        fail(f"{group}: no row folder with a ranks.json (give a group, e.g. runs/t1-8000bb/full/seed-0)")
    first = load_json(os.path.join(group, rows[0], "ranks.json"))
    manifest = first["manifest"]
    try:
        with open(manifest) as f:
            queries = [json.loads(line)["instance"] for line in f if line.strip()]
    except OSError as e:
        fail(f"{manifest} (the manifest {group}/{rows[0]}/ranks.json ranks): {e.strerror}; rebuild it with scripts/bench_data.sh")
    instances = set(queries)
    partner = {}
    for cat, copy, source in synth["near_duplicates"]:
        a, b = f"{cat}/{copy}", f"{cat}/{source}"
        if a in instances and b in instances:
            partner.setdefault(a, set()).add(b)
            partner.setdefault(b, set()).add(a)
    parts = {
        "near-duplicate in the gallery": [i for i, q in enumerate(queries) if q in partner],
        "no near-duplicate": [i for i, q in enumerate(queries) if q not in partner],
    }
    n_with = len(parts["near-duplicate in the gallery"])
    print(
        f"{manifest}: {len(queries)} test queries, {len(instances)} instances; "
        f"{len(partner)} instances ({n_with} queries) have a near-duplicate among them"
    )
    head = " | ".join(f"{name}: R@1 / mAP ({len(ix)})" for name, ix in parts.items())
    print(f"| row | all: R@1 | {head} | R@1 misses |")
    print("|---|---|" + "---|" * len(parts) + "---|")
    for row in rows:
        d = load_json(os.path.join(group, row, "ranks.json"))
        if d["manifest"] != manifest:
            fail(f"{group}/{row}/ranks.json ranks {d['manifest']}, not {manifest}")
        ranks = d["positive_ranks"]
        if len(ranks) != len(queries):
            fail(f"{group}/{row}/ranks.json has {len(ranks)} queries, {manifest} {len(queries)}")
        hit = [bool(r) and r[0] == 1 for r in ranks]
        cells = []
        for ix in parts.values():
            r1 = 100 * sum(hit[i] for i in ix) / max(len(ix), 1)
            ap = 100 * sum(average_precision(ranks[i]) for i in ix) / max(len(ix), 1)
            cells.append(f"{r1:.1f} / {ap:.2f}")
        missed = [len(queries) - sum(hit)] + [sum(not hit[i] for i in ix) for ix in parts.values()]
        print(
            f"| {row} | {100 * sum(hit) / len(hit):.1f} | " + " | ".join(cells)
            + f" | {missed[0]} ({missed[1]} + {missed[2]}) |"
        )


if __name__ == "__main__":
    main()
