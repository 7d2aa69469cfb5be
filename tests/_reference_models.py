"""Test helpers: reference torch models (transformers, and an independent NeoBERT written from the spec).

Only tests import this (torch / transformers are test extras).
"""
from __future__ import annotations

import math

import numpy as np
import torch


def randomize_(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give LayerNorm weights (1 + 0.5 N) / biases (N), layer scales (gamma / lambda1), CLS / register /
    mask tokens and all other biases random O(1) values; returns the model in eval mode.

    Default inits (gamma 1e-6, LN weight 1, bias 0, zero biases) would hide bugs in those paths.
    """
    g = torch.Generator().manual_seed(seed)
    rnd = lambda p: torch.randn(p.shape, generator=g)
    with torch.no_grad():
        norms = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.LayerNorm)}
        for name, p in model.named_parameters():
            if id(p) in norms:
                p.copy_(1 + 0.5 * rnd(p))
            elif name.endswith(("bias", "gamma", "lambda1", "cls_token", "register_tokens", "mask_token")):
                p.copy_(rnd(p))
    return model.eval()


def to_nchw_normalized(x_nhwc: np.ndarray) -> torch.Tensor:
    """[B,H,W,3] in [0,1] -> ImageNet-normalised torch [B,3,H,W] (transformers models take that)."""
    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    return torch.from_numpy(((x_nhwc - mean) / std).transpose(0, 3, 1, 2).copy())


def neobert_swiglu_hidden(intermediate: int) -> int:
    h = int(2 * intermediate / 3)
    return 8 * math.ceil(h / 8)


def neobert_random_state_dict(vocab, hidden, layers, heads, intermediate, seed=0) -> dict[str, torch.Tensor]:
    """A random state dict with the released NeoBERT key names (``model.*`` + MLM ``decoder.*``)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g) * (1.0 / math.sqrt(s[-1]))
    f = neobert_swiglu_hidden(intermediate)
    sd = {"model.encoder.weight": torch.randn(vocab, hidden, generator=g),
          "model.layer_norm.weight": 1 + 0.3 * torch.randn(hidden, generator=g),
          "decoder.weight": r(vocab, hidden), "decoder.bias": torch.randn(vocab, generator=g)}
    for i in range(layers):
        p = f"model.transformer_encoder.{i}."
        sd[p + "qkv.weight"] = r(3 * hidden, hidden)
        sd[p + "wo.weight"] = r(hidden, hidden)
        sd[p + "ffn.w12.weight"] = r(2 * f, hidden)
        sd[p + "ffn.w3.weight"] = r(hidden, f)
        sd[p + "attention_norm.weight"] = 1 + 0.3 * torch.randn(hidden, generator=g)
        sd[p + "ffn_norm.weight"] = 1 + 0.3 * torch.randn(hidden, generator=g)
    return sd


def neobert_reference(sd: dict[str, torch.Tensor], ids: torch.Tensor, mask: torch.Tensor, heads: int,
                      eps: float = 1e-5, theta: float = 10000.0) -> torch.Tensor:
    """Independent NeoBERT forward from the spec (dem_architecture.md section 4), float64.

    ``ids [B, L]`` long, ``mask [B, L]`` bool (True = attend) -> final-normed ``[B, L, D]``.
    RoPE via ``torch.view_as_complex``; attention via explicit softmax with -inf on masked keys.
    """
    sd = {k: v.double() for k, v in sd.items()}
    x = sd["model.encoder.weight"][ids]
    b, l, d = x.shape
    hd = d // heads
    n_layers = len({k.split(".")[2] for k in sd if k.startswith("model.transformer_encoder.")})
    freqs = theta ** (-torch.arange(0, hd, 2, dtype=torch.float64) / hd)
    rot = torch.polar(torch.ones(l, hd // 2, dtype=torch.float64),
                      torch.arange(l, dtype=torch.float64)[:, None] * freqs[None])  # [L, hd/2]

    def rms(v, w):
        return v / torch.sqrt((v * v).mean(-1, keepdim=True) + eps) * w

    def rope(v):  # [B, L, H, hd]
        c = torch.view_as_complex(v.reshape(b, l, heads, hd // 2, 2).contiguous())
        return torch.view_as_real(c * rot[None, :, None]).reshape(b, l, heads, hd)

    for i in range(n_layers):
        p = f"model.transformer_encoder.{i}."
        h = rms(x, sd[p + "attention_norm.weight"])
        qkv = (h @ sd[p + "qkv.weight"].T).reshape(b, l, heads, 3 * hd)
        q, k, v = qkv[..., :hd], qkv[..., hd:2 * hd], qkv[..., 2 * hd:]
        q, k = rope(q), rope(k)
        s = torch.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(hd)
        s = s.masked_fill(~mask[:, None, None, :], float("-inf"))
        a = torch.einsum("bhqk,bkhd->bqhd", s.softmax(-1), v).reshape(b, l, d)
        x = x + a @ sd[p + "wo.weight"].T
        h = rms(x, sd[p + "ffn_norm.weight"])
        g12 = h @ sd[p + "ffn.w12.weight"].T
        g1, g2 = g12.chunk(2, -1)
        x = x + (torch.nn.functional.silu(g1) * g2) @ sd[p + "ffn.w3.weight"].T
    return rms(x, sd["model.layer_norm.weight"])
