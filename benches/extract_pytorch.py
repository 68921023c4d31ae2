"""PyTorch reference for `epirank extract --model pretrained`: the same
manifest, the same test-time preprocessing (shorter side → SIZE, centre
crop), the same EfficientNet-Lite0 (reference model of
scripts/parity/backbones.py with the shipped weights), the same output
(pooled, L2-normalised 320-channel map), on 2 threads. Prints images/s,
end to end (decode + forward), to compare with the images/s that
`epirank extract` prints for the same manifest on the same machine.

Usage:
    .venv/bin/python benches/extract_pytorch.py --manifest M.jsonl [--size 224 --batch 32 --threads 2 --limit N]
"""
import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts" / "parity"))
from backbones import load_lite0  # noqa: E402

LITE0_MEAN, LITE0_STD = 127.0 / 255.0, 128.0 / 255.0


def root_of(manifest):
    info = manifest.parent / "dataset.json"
    return pathlib.Path(json.loads(info.read_text())["root"]) if info.exists() else manifest.parent


def preprocess(path, size):
    img = Image.open(path).convert("RGB")
    w, h = img.size
    s = size / min(w, h)
    img = img.resize((max(size, round(w * s)), max(size, round(h * s))), Image.BILINEAR)
    w, h = img.size
    l, t = (w - size) // 2, (h - size) // 2
    x = torch.from_numpy(np.asarray(img.crop((l, t, l + size, t + size)), dtype=np.float32) / 255.0)
    return ((x - LITE0_MEAN) / LITE0_STD).permute(2, 0, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--manifest", required=True, type=pathlib.Path)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    root = root_of(args.manifest)
    paths = [root / json.loads(l)["path"] for l in args.manifest.read_text().splitlines() if l.strip()]
    if args.limit:
        paths = paths[: args.limit]
    model = load_lite0()
    t0 = time.time()
    out = []
    with torch.no_grad():
        for i in range(0, len(paths), args.batch):
            x = torch.stack([preprocess(p, args.size) for p in paths[i:i + args.batch]])
            blocks, _ = model.taps(x)
            g = blocks.mean((2, 3))
            out.append(g / g.norm(dim=1, keepdim=True).clamp_min(1e-12))
    dt = time.time() - t0
    print(f"pytorch extract: {len(paths)} images in {dt:.1f} s = {len(paths) / dt:.1f} images/s "
          f"({args.threads} threads, batch {args.batch}, {args.size} px)")


if __name__ == "__main__":
    main()
