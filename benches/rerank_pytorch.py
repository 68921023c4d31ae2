"""PyTorch reference for `epirank bench rerank`: the RRT (MatchERT of
scripts/parity/rrt.py, the official DETR post-norm encoder on
nn.MultiheadAttention, with the paper's configuration: 6 layers, 4 heads,
d 128, FF 1024) scoring one query's 7×7×128 token map against PAIRS random
candidates, match logits only, in eval mode under torch.inference_mode.

--precision fp32: plain fp32. --precision bf16: torch.autocast("cpu",
dtype=torch.bfloat16), PyTorch's own mixed precision (weights cast per
call, activations bf16 out of every matmul).
--attention official: nn.MultiheadAttention as the official code calls it
(need_weights=True, so the head-averaged attention is materialised);
--attention fast: need_weights=False, which lets PyTorch take its fused
scaled-dot-product kernel — the strongest plain-PyTorch reference.
--peak also measures the 2048² matmul rate in that precision.

Prints one JSON line with the median ms per batch.

Usage:
    .venv/bin/python benches/rerank_pytorch.py [--pairs 100 --threads 2 --precision fp32 --attention official --peak]
"""
import argparse
import contextlib
import json
import pathlib
import statistics
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts" / "parity"))
import rrt  # noqa: E402


def score(matcher, src_local, tgt_local, need_weights):
    """MatchERT's match logits without the attention outputs."""
    b, d, h, w = src_local.shape
    pos = rrt.sine_pos(d, h, w)
    seg = matcher.seg_encoder.weight
    src = (src_local.flatten(2) + pos + seg[2][None, :, None]).permute(0, 2, 1)
    tgt = (tgt_local.flatten(2) + pos + seg[3][None, :, None]).permute(0, 2, 1)
    cls = seg[0].expand(b, 1, d)
    sep = seg[1].expand(b, 1, d)
    x = torch.cat([cls, src, sep, tgt], 1).permute(1, 0, 2)  # [L, B, d]
    for layer in matcher.encoder.layers:
        a = layer.self_attn(x, x, value=x, need_weights=need_weights)[0]
        x = layer.norm1(x + a)
        x = layer.norm2(x + layer.linear2(torch.relu(layer.linear1(x))))
    return matcher.classifier(x[0]).view(-1).float()


def gemm_peak(dtype, size=2048, iters=10):
    a = torch.randn(size, size).to(dtype)
    b = torch.randn(size, size).to(dtype)
    times = []
    for i in range(iters + 1):
        t0 = time.perf_counter()
        (a @ b).sum().item()
        if i:
            times.append(time.perf_counter() - t0)
    return 2 * size ** 3 / statistics.median(times) / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    ap.add_argument("--attention", choices=["official", "fast"], default="official")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--peak", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    rrt.LAYERS, rrt.FF = 6, 1024
    matcher = rrt.MatchERT().eval()
    q = torch.randn(1, 128, 7, 7).expand(a.pairs, -1, -1, -1)
    c = torch.randn(a.pairs, 128, 7, 7)
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if a.precision == "bf16" else contextlib.nullcontext
    times = []
    with torch.inference_mode():
        for i in range(a.warmup + a.iters):
            t0 = time.perf_counter()
            with ctx():
                logits = score(matcher, q, c, a.attention == "official")
            v = logits.tolist()
            assert all(x == x for x in v)
            if i >= a.warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    out = {"bench": "rerank", "impl": "pytorch", "attention": a.attention, "pairs": a.pairs,
           "precision": a.precision, "threads": a.threads, "ms": statistics.median(times),
           "torch": torch.__version__}
    if a.peak:
        out["peak_gflops"] = gemm_peak(torch.bfloat16 if a.precision == "bf16" else torch.float32)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
