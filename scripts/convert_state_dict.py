"""Converts a PyTorch state_dict checkpoint (.pth/.pt: e.g. torchvision's
ImageNet ResNet-50 `resnet50-0676ba61.pth`, or an official RRT checkpoint)
into safetensors, which epirank reads with strict name checks.

Usage:
    .venv/bin/python scripts/convert_state_dict.py --in resnet50-0676ba61.pth --out resnet50.safetensors [--key state_dict] [--strip-prefix module.]

Then: `epirank extract --model resnet50:resnet50.safetensors …`.
"""
import argparse
import os
import pathlib

import torch
from safetensors.torch import save_file


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--in", dest="src", required=True, type=pathlib.Path)
    ap.add_argument("--out", required=True, type=pathlib.Path)
    ap.add_argument("--key", default=None, help="take the state_dict from this key of a saved dict (e.g. state_dict)")
    ap.add_argument("--strip-prefix", default="", help="remove this prefix from every name (e.g. module.)")
    args = ap.parse_args()
    obj = torch.load(args.src, map_location="cpu", weights_only=False)
    if args.key:
        obj = obj[args.key]
    if not isinstance(obj, dict):
        raise SystemExit(f"error: {args.src} holds a {type(obj).__name__}, not a state_dict; pass --key")
    tensors = {}
    for k, v in obj.items():
        if isinstance(v, torch.Tensor):
            name = k[len(args.strip_prefix):] if args.strip_prefix and k.startswith(args.strip_prefix) else k
            tensors[name] = v.detach().contiguous().clone()
    tmp = args.out.with_suffix(f".tmp{os.getpid()}")
    save_file(tensors, str(tmp))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}: {len(tensors)} tensors")


if __name__ == "__main__":
    main()
