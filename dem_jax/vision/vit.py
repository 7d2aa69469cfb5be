"""DINOv3 ViT (transformers ``DINOv3ViTModel``) in flax.linen.

Tokens: [CLS, R registers, patches row-major]; axial RoPE (theta 100, rotate-half, patch centres in
[-1, 1], [y-angles, x-angles] tiled twice) on patch tokens only; pre-norm blocks with layer scale;
no key bias. Input ``[B, H, W, 3]`` float in [0, 1] (ImageNet normalisation inside; H, W multiples of
the patch size). Output: the final-normed patch tokens ``[B, (H/16)*(W/16), D]`` (256 x 768 for
ViT-B/16 at 256 px).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dem_jax.checkpoints.hf import Rule, conv_rules, dense_rules, norm_rules
from dem_jax.vision.convnext import IMAGENET_MEAN, IMAGENET_STD


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Architecture of a DINOv3 ViT (fields named as in ``DINOv3ViTConfig``)."""

    hidden_size: int = 384
    intermediate_size: int = 1536
    num_hidden_layers: int = 12
    num_attention_heads: int = 6
    patch_size: int = 16
    num_register_tokens: int = 4
    layer_norm_eps: float = 1e-5
    rope_theta: float = 100.0
    layerscale_value: float = 1.0
    query_bias: bool = True
    key_bias: bool = False
    value_bias: bool = True
    proj_bias: bool = True
    mlp_bias: bool = True
    use_gated_mlp: bool = False
    num_channels: int = 3

    def __post_init__(self):
        if self.hidden_size % self.num_attention_heads or (self.hidden_size // self.num_attention_heads) % 4:
            raise ValueError(f"hidden_size {self.hidden_size} / heads {self.num_attention_heads} must give a "
                             "head dim divisible by 4 (axial RoPE)")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads

    _HUB_FIELDS = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                   "patch_size", "num_register_tokens", "layer_norm_eps", "rope_theta",
                   "layerscale_value", "query_bias", "key_bias", "value_bias", "proj_bias", "mlp_bias",
                   "use_gated_mlp", "num_channels")

    def hub_config(self) -> dict[str, Any]:
        """The transformers ``config.json`` dict of this architecture."""
        cfg = {f: getattr(self, f) for f in self._HUB_FIELDS}
        return cfg | {"model_type": "dinov3_vit", "architectures": ["DINOv3ViTModel"],
                      "hidden_act": "gelu", "drop_path_rate": 0.0}

    @classmethod
    def from_hub_config(cls, cfg: dict[str, Any]) -> "ViTConfig":
        if cfg.get("model_type", "dinov3_vit") != "dinov3_vit":
            raise ValueError(f"config model_type {cfg.get('model_type')!r} is not dinov3_vit")
        act = cfg.get("hidden_act", "gelu")
        if act not in ("gelu", "silu"):
            raise ValueError(f"unsupported hidden_act {act!r}")
        if act == "silu" and not cfg.get("use_gated_mlp"):
            raise ValueError("hidden_act 'silu' is only supported with use_gated_mlp")
        ps = cfg.get("patch_size", 16)
        ps = ps[0] if isinstance(ps, (list, tuple)) else ps
        return cls(**{f: cfg[f] for f in cls._HUB_FIELDS if f in cfg and f != "patch_size"}, patch_size=ps)


_SIZES = {
    "small": ViTConfig(),
    "base": ViTConfig(hidden_size=768, intermediate_size=3072, num_attention_heads=12),
    "test": ViTConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                      num_register_tokens=2),
}


def vit_config(size: str) -> ViTConfig:
    """``"small"`` (ViT-S/16), ``"base"`` (ViT-B/16) or ``"test"`` (tiny random)."""
    if size not in _SIZES:
        raise ValueError(f"unknown ViT size {size!r}; choose from {sorted(_SIZES)}")
    return _SIZES[size]


def rope_tables(grid_h: int, grid_w: int, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos, sin ``[grid_h*grid_w, head_dim]`` float32 of DINOv3's axial RoPE (eval: no jitter)."""
    inv_freq = 1.0 / theta ** (jnp.arange(head_dim // 4, dtype=jnp.float32) * 4.0 / head_dim)
    cy = (jnp.arange(grid_h, dtype=jnp.float32) + 0.5) / grid_h
    cx = (jnp.arange(grid_w, dtype=jnp.float32) + 0.5) / grid_w
    coords = jnp.stack(jnp.meshgrid(cy, cx, indexing="ij"), -1).reshape(-1, 2) * 2.0 - 1.0
    ang = 2 * math.pi * coords[:, :, None] * inv_freq[None, None, :]  # [N, 2, hd/4]
    ang = jnp.tile(ang.reshape(-1, head_dim // 2), (1, 2))
    return jnp.cos(ang), jnp.sin(ang)


def _rotate_half(x):
    h = x.shape[-1] // 2
    return jnp.concatenate([-x[..., h:], x[..., :h]], -1)


def apply_rope_patches(x, cos, sin):
    """Rotate-half RoPE on the last ``N`` tokens of ``x [B, T, heads, hd]`` (prefix tokens untouched)."""
    n = cos.shape[0]
    pre, pat = x[:, :-n], x[:, -n:]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    pat32 = pat.astype(jnp.float32)
    rot = (pat32 * c + _rotate_half(pat32) * s).astype(x.dtype)
    return jnp.concatenate([pre, rot], 1)


class ViTAttention(nn.Module):
    """Separate q/k/v/o projections, scale head_dim^-0.5, softmax in float32."""

    config: ViTConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, cos, sin):
        c = self.config
        b, t, _ = x.shape
        def proj(name, bias):
            y = nn.Dense(c.hidden_size, use_bias=bias, dtype=self.dtype, name=name)(x)
            return y.reshape(b, t, c.num_attention_heads, c.head_dim)
        q, k, v = proj("q_proj", c.query_bias), proj("k_proj", c.key_bias), proj("v_proj", c.value_bias)
        q, k = apply_rope_patches(q, cos, sin), apply_rope_patches(k, cos, sin)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) * c.head_dim ** -0.5
        w = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        o = jnp.einsum("bhqk,bkhd->bqhd", w, v).reshape(b, t, c.hidden_size)
        return nn.Dense(c.hidden_size, use_bias=c.proj_bias, dtype=self.dtype, name="o_proj")(o)


class ViTLayer(nn.Module):
    """Pre-norm block: ``x + ls1 * attn(norm1 x)``, then ``x + ls2 * mlp(norm2 x)``."""

    config: ViTConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, cos, sin):
        c = self.config
        ln = lambda n: nn.LayerNorm(c.layer_norm_eps, use_fast_variance=False, dtype=self.dtype, name=n)
        ls = lambda n: self.param(n, nn.initializers.constant(c.layerscale_value), (c.hidden_size,))
        x = x + ViTAttention(c, self.dtype, name="attention")(ln("norm1")(x), cos, sin) * ls("layer_scale1")
        h = ln("norm2")(x)
        dense = lambda n, d: nn.Dense(d, use_bias=c.mlp_bias, dtype=self.dtype, name=n)
        if c.use_gated_mlp:
            h = nn.silu(dense("gate_proj", c.intermediate_size)(h)) * dense("up_proj", c.intermediate_size)(h)
        else:
            h = nn.gelu(dense("up_proj", c.intermediate_size)(h), approximate=False)
        return x + dense("down_proj", c.hidden_size)(h) * ls("layer_scale2")


class DINOv3ViT(nn.Module):
    """DINOv3 ViT. ``__call__(x [B, H, W, 3] in [0, 1]) -> patch tokens float32 [B, N, D]``.

    ``return_all=True`` gives ``{"last_hidden_state": [B, 1+R+N, D], "hidden_states": [embeddings,
    block outputs...]}`` (as transformers). dtype: compute dtype (params stay float32).
    """

    config: ViTConfig
    return_all: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = self.config
        p = c.patch_size
        if x.ndim != 4 or x.shape[-1] != c.num_channels or x.shape[1] % p or x.shape[2] % p:
            raise ValueError(f"DINOv3ViT expects [B, H, W, {c.num_channels}] with H, W multiples of {p}, "
                             f"got {x.shape}")
        b, gh, gw = x.shape[0], x.shape[1] // p, x.shape[2] // p
        mean, std = jnp.asarray(IMAGENET_MEAN), jnp.asarray(IMAGENET_STD)
        h = ((x.astype(jnp.float32) - mean) / std).astype(self.dtype)
        h = nn.Conv(c.hidden_size, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype,
                    name="patch_embeddings")(h).reshape(b, gh * gw, c.hidden_size)
        init = nn.initializers.truncated_normal(0.02)
        cls = self.param("cls_token", init, (1, 1, c.hidden_size))
        self.param("mask_token", nn.initializers.zeros, (1, 1, c.hidden_size))  # pre-training only
        reg = self.param("register_tokens", init, (1, c.num_register_tokens, c.hidden_size))
        prefix = jnp.concatenate([cls, reg], 1).astype(h.dtype)
        h = jnp.concatenate([jnp.broadcast_to(prefix, (b,) + prefix.shape[1:]), h], 1)
        cos, sin = rope_tables(gh, gw, c.head_dim, c.rope_theta)
        hidden = [h]
        for i in range(c.num_hidden_layers):
            h = ViTLayer(c, self.dtype, name=f"layer_{i}")(h, cos, sin)
            hidden.append(h)
        out = nn.LayerNorm(c.layer_norm_eps, use_fast_variance=False, dtype=self.dtype,
                           name="norm")(h).astype(jnp.float32)
        if self.return_all:
            return {"last_hidden_state": out, "hidden_states": [t.astype(jnp.float32) for t in hidden]}
        return out[:, 1 + c.num_register_tokens:]


def vit_rules(config: ViTConfig) -> list[Rule]:
    """Hub key <-> flax path rules (hub names of ``DINOv3ViTModel.save_pretrained``)."""
    c = config
    rules: list[Rule] = [(f"embeddings.{n}", (n,), "id") for n in ("cls_token", "mask_token", "register_tokens")]
    rules += conv_rules("embeddings.patch_embeddings", ("patch_embeddings",))
    for i in range(c.num_hidden_layers):
        hub, p = f"layer.{i}", (f"layer_{i}",)
        rules += norm_rules(f"{hub}.norm1", p + ("norm1",)) + norm_rules(f"{hub}.norm2", p + ("norm2",))
        for n, bias in (("q_proj", c.query_bias), ("k_proj", c.key_bias), ("v_proj", c.value_bias),
                        ("o_proj", c.proj_bias)):
            rules += dense_rules(f"{hub}.attention.{n}", p + ("attention", n), bias)
        for n in ("layer_scale1", "layer_scale2"):
            rules.append((f"{hub}.{n}.lambda1", p + (n,), "id"))
        for n in (("gate_proj",) if c.use_gated_mlp else ()) + ("up_proj", "down_proj"):
            rules += dense_rules(f"{hub}.mlp.{n}", p + (n,), c.mlp_bias)
    return rules + norm_rules("norm", ("norm",))
