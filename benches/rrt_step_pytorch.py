"""PyTorch reference for `epirank bench rrt-step`: one frozen-RRT training
step in plain PyTorch with the same shapes and work — the local head (1×1
conv 320→128) on the maps of b anchors, b positives and b negatives, the
RRT (MatchERT of scripts/parity/rrt.py with the full configuration: 6
layers, 4 heads, d 128, FF 1024) on the b positive and b negative pairs,
BCE on the match logits, backward, gradient-norm clipping at 1, Adam at
3e-4. Prints one JSON line with the median ms per step.

Usage:
    .venv/bin/python benches/rrt_step_pytorch.py [--batch 16 --threads 2 --warmup 3 --iters 20 --autocast]
"""
import argparse
import json
import pathlib
import statistics
import sys
import time

import torch
from torch import nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts" / "parity"))
import rrt  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--autocast", action="store_true", help="the forward under CPU bf16 autocast")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    rrt.LAYERS, rrt.FF = 6, 1024
    matcher = rrt.MatchERT()
    remap = nn.Conv2d(320, 128, 1)
    params = list(matcher.parameters()) + list(remap.parameters())
    opt = torch.optim.Adam(params, lr=3e-4)
    n = max(4 * a.batch, 8)
    pool = torch.randn(n, 320, 7, 7)
    b = a.batch
    labels = torch.cat([torch.ones(b), torch.zeros(b)])
    times = []
    for i in range(a.warmup + a.iters):
        ix = torch.randint(0, n, (3 * b,))
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=False)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.autocast):
            tokens = remap(pool.index_select(0, ix))
            src = tokens[:b].repeat(2, 1, 1, 1)
            tgt = tokens[b:]
            logits, _, _ = matcher(src, tgt)
        logits = logits.float()
        loss = nn.functional.binary_cross_entropy_with_logits(logits, labels)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if i >= a.warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({"bench": "rrt-step", "impl": "pytorch", "batch": b, "threads": a.threads,
                      "precision": "bf16" if a.autocast else "fp32",
                      "ms": statistics.median(times)}))


if __name__ == "__main__":
    main()
