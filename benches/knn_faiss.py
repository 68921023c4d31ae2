"""faiss reference for `epirank bench knn`: exact top-k by inner product
with faiss-cpu's IndexFlatIP over the very descriptors and queries that
`epirank bench knn --save DIR` searched, on the same threads; prints one
JSON line with faiss's median ms for all the queries at once (one warm-up,
then REPEATS timed searches) and how far its results agree with epirank's
(`exact.i64`): the fraction of queries with the same top-k set, and with
the same order. faiss sums the products in another order (BLAS), so
near-ties may swap; a different set means a different result.

Usage:
    .venv/bin/python benches/knn_faiss.py DIR [--threads 2 --repeats 5]
"""
import argparse
import json
import pathlib
import statistics
import time

import faiss
import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=pathlib.Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    faiss.omp_set_num_threads(a.threads)
    meta = json.loads((a.dir / "meta.json").read_text())
    n, dim, nq, k = meta["n"], meta["dim"], meta["queries"], meta["k"]
    base = np.fromfile(a.dir / "base.f32", dtype="<f4").reshape(n, dim)
    queries = np.fromfile(a.dir / "queries.f32", dtype="<f4").reshape(nq, dim)
    ours = np.fromfile(a.dir / "exact.i64", dtype="<i8").reshape(nq, k)
    t0 = time.perf_counter()
    index = faiss.IndexFlatIP(dim)
    index.add(base)
    add_s = time.perf_counter() - t0
    _, ids = index.search(queries, k)
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        _, again = index.search(queries, k)
        times.append((time.perf_counter() - t0) * 1e3)
        assert (again == ids).all()
    same_set = float(np.mean([set(x) == set(y) for x, y in zip(ids, ours)]))
    same_order = float(np.mean([(x == y).all() for x, y in zip(ids, ours)]))
    print(json.dumps({
        "bench": "knn", "impl": "faiss", "faiss": faiss.__version__, "n": n, "dim": dim,
        "queries": nq, "k": k, "threads": a.threads, "add_s": add_s,
        "exact_batch_ms": statistics.median(times), "same_set": same_set, "same_order": same_order,
    }))


if __name__ == "__main__":
    main()
