"""One EfficientNet-Lite0 training step in plain PyTorch (forward, backward,
Adam; batch 32 at 224², the backbone stage of `train global
--finetune-backbone`), under glibc's default allocator and under the heap
setting that `epirank` applies at start (`crates/epirank/src/alloc.rs`:
`mallopt(M_MMAP_MAX, 0)`, `mallopt(M_TRIM_THRESHOLD, INT_MAX)`), each in its
own process, back to back. Prints one JSON line per setting (median seconds
per step after one warm-up step, the process's user and system CPU seconds,
its minor page faults) and the ratio.

With glibc's defaults every buffer above the mmap threshold is a fresh
mmap, so each step faults its activations in again; where page faults are
dear (VMs) that is most of the step.

Usage:
    .venv/bin/python benches/alloc_probe.py [--steps 6 --batch 32 --threads 2]
"""
import argparse
import ctypes
import json
import pathlib
import resource
import statistics
import subprocess
import sys
import time

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4


def step_times(args):
    import torch

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts" / "parity"))
    from backbones import load_lite0

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = load_lite0().train()
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    x = torch.randn(args.batch, 3, 224, 224)
    times = []
    for _ in range(args.steps + 1):
        t = time.perf_counter()
        opt.zero_grad()
        blocks, _ = net.taps(x)  # the 320-channel 7×7 map epirank taps
        blocks.pow(2).mean().backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return times[1:]


def child(args):
    if args.heap:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(M_MMAP_MAX, 0) == 1 and libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1) == 1
        if not ok:
            sys.exit("mallopt refused the heap setting")
    times = step_times(args)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({
        "allocator": "heap" if args.heap else "glibc-defaults",
        "step_s": statistics.median(times),
        "user_s": round(ru.ru_utime, 1),
        "sys_s": round(ru.ru_stime, 1),
        "minor_faults": ru.ru_minflt,
        "batch": args.batch,
        "threads": args.threads,
    }))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--heap", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    rows = []
    for heap in (False, True):
        cmd = [sys.executable, __file__, "--child", "--steps", str(args.steps), "--batch", str(args.batch),
               "--threads", str(args.threads)] + (["--heap"] if heap else [])
        line = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        print(line)
        rows.append(json.loads(line))
    a, b = rows
    print(f"Lite0 training step, batch {args.batch}, {args.threads} threads: glibc defaults {a['step_s']:.2f} s, "
          f"heap {b['step_s']:.2f} s: {a['step_s'] / b['step_s']:.2f}x faster")


if __name__ == "__main__":
    main()
