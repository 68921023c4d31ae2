"""Keep the small, textual record of an `experiment table1` folder in git.

Run folders (`runs/`) hold checkpoints and caches and are not committed; a
new machine starts without them. This copies what a table and its
validation numbers are made of into `DEST` (committed, e.g.
`results/table1-500bb`):

- `preset.json` and every `table1*.md` of the folder;
- every finished row's `metrics.json` and `ranks.json`
  (`<setting>/seed-N/<method>/`; the ranks, about 50 KB per row, are what
  `scripts/near_duplicates.py` splits by near-duplicate);
- every run's `config.json`, `log.jsonl` and `state.json` (what
  `scripts/table1_val.py` reads; no weights).

Only row groups whose every row has its `metrics.json` are kept, so a
restored group never mixes finished rows with missing run folders.

    python3 scripts/keep_results.py save SRC DEST     # runs/… → results/…
    python3 scripts/keep_results.py restore DEST SRC  # results/… → runs/…

`restore` copies the rows' `metrics.json` and `preset.json` only (never a
run's `state.json`, which would name checkpoints that are not there):
`experiment table1` then reads those rows back instead of training them,
and trains only what is missing. Nothing is overwritten.
"""
import pathlib
import shutil
import sys

RUN_FILES = ("config.json", "log.jsonl", "state.json")
ROW_FILES = ("metrics.json", "ranks.json")


def groups(root):
    """`<setting>/seed-N` folders under `root`."""
    return sorted(p for p in root.glob("*/seed-*") if p.is_dir())


def rows(group):
    return sorted(p for p in group.iterdir() if p.is_dir())


def complete(group):
    rs = rows(group)
    return bool(rs) and all((r / "metrics.json").is_file() for r in rs)


def keeps(f, group):
    """Whether `save` keeps file `f` of `group`: a row's own `metrics.json`
    or `ranks.json` (`group/<method>/`), or a run's config, log or state
    (deeper down)."""
    row_level = f.parent.parent == group
    return f.name in ROW_FILES if row_level else f.name in RUN_FILES


def copy(src, dst, overwrite):
    if dst.exists() and not overwrite:
        if dst.read_bytes() != src.read_bytes():
            sys.exit(f"{dst}: exists and differs from {src}; move it aside first")
        return 0
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return 1


def save(src, dst):
    n = 0
    for f in [src / "preset.json", *sorted(src.glob("table1*.md"))]:
        if f.is_file():
            n += copy(f, dst / f.name, overwrite=f.suffix == ".md")
    kept = skipped = 0
    for g in groups(src):
        if not complete(g):
            skipped += 1
            continue
        kept += 1
        rel = g.relative_to(src)
        for f in sorted(g.rglob("*")):
            if f.is_file() and keeps(f, g):
                n += copy(f, dst / rel / f.relative_to(g), overwrite=True)
    print(f"kept {kept} complete row groups ({skipped} unfinished left out), {n} files written under {dst}")


def restore(kept_dir, runs_dir):
    n = 0
    if (kept_dir / "preset.json").is_file():
        n += copy(kept_dir / "preset.json", runs_dir / "preset.json", overwrite=False)
    for g in groups(kept_dir):
        rel = g.relative_to(kept_dir)
        for r in rows(g):
            if (r / "metrics.json").is_file():
                n += copy(r / "metrics.json", runs_dir / rel / r.name / "metrics.json", overwrite=False)
    print(f"restored {n} files under {runs_dir}")


def main():
    if len(sys.argv) != 4 or sys.argv[1] not in ("save", "restore"):
        sys.exit(__doc__)
    a, b = pathlib.Path(sys.argv[2]), pathlib.Path(sys.argv[3])
    if not a.is_dir():
        sys.exit(f"{a}: no such folder")
    (save if sys.argv[1] == "save" else restore)(a, b)


if __name__ == "__main__":
    main()
