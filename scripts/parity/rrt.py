"""Reference RRT (MatchERT of the official RRT code) in plain PyTorch, and
the parity fixture the Rust tests compare against.

The encoder is DETR's post-norm TransformerEncoderLayer built on
nn.MultiheadAttention (ReLU, dropout 0); tokens are
[CLS, src_1..src_{s^2}, SEP, tgt_1..tgt_{s^2}] with a 4-row segment table
(CLS=0, SEP=1, query=2, reference=3) and DETR's normalised sine position
encoding (64 features per axis, scale 2.0) added to the local tokens.
The raw cross-attention logits of the last layer are Q K^T / sqrt(d_h)
from its input, per head, then averaged over heads.

Usage:
    .venv/bin/python scripts/parity/rrt.py --out crates/epirank-model/tests/fixtures/rrt_parity.safetensors

The fixture uses a reduced but structurally complete configuration
(3 layers, FF 256, d = 128, 4 heads, s = 7, batch 2) so that it stays small
enough to check in; the Rust code is the same for every configuration.
"""
import argparse
import math
import os
import pathlib

import torch
from torch import nn
from safetensors.torch import save_file

D, HEADS, LAYERS, FF, S, BATCH = 128, 4, 3, 256, 7, 2
SEED = 20230618


def sine_pos(d, h, w):
    """DETR PositionEmbeddingSine(d//2, normalize=True, scale=2.0) on an all-valid h×w mask → [d, h*w]."""
    npf, temperature, scale, eps = d // 2, 10000.0, 2.0, 1e-6
    not_mask = torch.ones(1, h, w)
    y = not_mask.cumsum(1)
    x = not_mask.cumsum(2)
    y = y / (y[:, -1:, :] + eps) * scale
    x = x / (x[:, :, -1:] + eps) * scale
    dim_t = torch.arange(npf, dtype=torch.float32)
    dim_t = temperature ** (2 * (dim_t // 2) / npf)
    px = x[:, :, :, None] / dim_t
    py = y[:, :, :, None] / dim_t
    px = torch.stack((px[:, :, :, 0::2].sin(), px[:, :, :, 1::2].cos()), dim=4).flatten(3)
    py = torch.stack((py[:, :, :, 0::2].sin(), py[:, :, :, 1::2].cos()), dim=4).flatten(3)
    return torch.cat((py, px), dim=3).permute(0, 3, 1, 2)[0].reshape(d, h * w)


def epipolar_encoding(angles, d):
    """Integer harmonics of 2θ: [B, N] → [B, N, d] (sin block, then cos block)."""
    m = torch.arange(1, d // 2 + 1, dtype=torch.float32)
    phase = angles[..., None] * 2.0 * m
    return torch.cat([phase.sin(), phase.cos()], -1)


class EncoderLayer(nn.Module):
    def __init__(self):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(D, HEADS, dropout=0.0)
        self.linear1 = nn.Linear(D, FF)
        self.linear2 = nn.Linear(FF, D)
        self.norm1 = nn.LayerNorm(D)
        self.norm2 = nn.LayerNorm(D)

    def forward(self, src):  # [L, B, D]
        src2 = self.self_attn(src, src, value=src)[0]
        src = self.norm1(src + src2)
        src2 = self.linear2(torch.relu(self.linear1(src)))
        return self.norm2(src + src2)

    def raw_logits(self, src):  # [L, B, D] → [B, H, L, L]
        w, b = self.self_attn.in_proj_weight, self.self_attn.in_proj_bias
        q = src @ w[:D].T + b[:D]
        k = src @ w[D:2 * D].T + b[D:2 * D]
        L, B, _ = src.shape
        dh = D // HEADS
        q = q.reshape(L, B, HEADS, dh).permute(1, 2, 0, 3)
        k = k.reshape(L, B, HEADS, dh).permute(1, 2, 0, 3)
        return q @ k.transpose(-2, -1) / math.sqrt(dh)


class MatchERT(nn.Module):
    def __init__(self):
        super().__init__()
        self.seg_encoder = nn.Embedding(4, D)
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList([EncoderLayer() for _ in range(LAYERS)])
        self.classifier = nn.Linear(D, 1)
        for p in self.parameters():  # DETR's _reset_parameters
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src_local, tgt_local, src_angles=None, tgt_angles=None):
        b, d, h, w = src_local.shape
        pos = sine_pos(d, h, w)  # [d, n]
        seg = self.seg_encoder.weight
        src = src_local.flatten(2) + pos + seg[2][None, :, None]
        tgt = tgt_local.flatten(2) + pos + seg[3][None, :, None]
        src, tgt = src.permute(0, 2, 1), tgt.permute(0, 2, 1)  # [B, n, d]
        if src_angles is not None:
            src = src + epipolar_encoding(src_angles, d)
            tgt = tgt + epipolar_encoding(tgt_angles, d)
        cls = seg[0].expand(b, 1, d)
        sep = seg[1].expand(b, 1, d)
        x = torch.cat([cls, src, sep, tgt], 1).permute(1, 0, 2)  # [L, B, d]
        for i, layer in enumerate(self.encoder.layers):
            if i == len(self.encoder.layers) - 1:
                scores = layer.raw_logits(x)
            x = layer(x)
        logits = self.classifier(x[0]).view(-1)
        n = h * w
        a12 = scores[:, :, 1:1 + n, n + 2:].mean(1)
        a21 = scores[:, :, n + 2:, 1:1 + n].mean(1)
        return logits, a12, a21


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=pathlib.Path)
    args = ap.parse_args()
    torch.manual_seed(SEED)
    model = MatchERT().eval()
    # Non-trivial LayerNorm affine parameters and biases, so that a missing
    # term in the Rust code shows.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1:
                p.add_(0.1 * torch.randn_like(p))
    src = torch.randn(BATCH, D, S, S)
    tgt = torch.randn(BATCH, D, S, S)
    src_angles = torch.rand(BATCH, S * S) * math.pi
    tgt_angles = torch.rand(BATCH, S * S) * math.pi
    with torch.no_grad():
        logits, a12, a21 = model(src, tgt)
        logits_epe, _, _ = model(src, tgt, src_angles, tgt_angles)
    tensors = {f"matcher.{k}": v.contiguous() for k, v in model.state_dict().items()}
    tensors.update({
        "input.src_local": src, "input.tgt_local": tgt,
        "input.src_angles": src_angles, "input.tgt_angles": tgt_angles,
        "output.logits": logits, "output.a12": a12.contiguous(), "output.a21": a21.contiguous(),
        "output.logits_epe": logits_epe,
    })
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(f".tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={"layers": str(LAYERS), "ff": str(FF), "d": str(D), "heads": str(HEADS), "seed": str(SEED)})
    os.replace(tmp, args.out)
    print(f"wrote {args.out}: logits {logits.tolist()}")


if __name__ == "__main__":
    main()
