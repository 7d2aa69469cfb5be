"""DINOv3 ConvNeXt (transformers ``DINOv3ConvNextModel``) in flax.linen, NHWC.

Input: float images ``[B, H, W, 3]`` in [0, 1]; ImageNet normalisation happens inside.
Output: the token grid of one stage, ``[B, (H/s)*(W/s), C_s]`` with token = y*W_s + x, un-normalised
(default: the third stage, stride 16, 512-d for base: ``[B, 256, 512]`` at 256 px), or
``out_stage="final"``: the final-LayerNorm patch tokens of stage 4 (stride 32).

Parameters mirror the hub layout (see :func:`convnext_rules`); all sizes keep stage 4 and the final
LayerNorm so that checkpoints load and save strictly.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from dem_jax.checkpoints.hf import Rule, conv_rules, dense_rules, norm_rules

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class ConvNeXtConfig:
    """Architecture of a DINOv3 ConvNeXt (fields named as in ``DINOv3ConvNextConfig``)."""

    depths: tuple[int, ...] = (3, 3, 9, 3)
    hidden_sizes: tuple[int, ...] = (96, 192, 384, 768)
    layer_norm_eps: float = 1e-6
    layer_scale_init_value: float = 1e-6
    num_channels: int = 3

    def __post_init__(self):
        if len(self.depths) != len(self.hidden_sizes) or not self.depths:
            raise ValueError(f"depths {self.depths} and hidden_sizes {self.hidden_sizes} must have "
                             "the same non-zero length")

    @property
    def num_stages(self) -> int:
        return len(self.depths)

    def hub_config(self) -> dict[str, Any]:
        """The transformers ``config.json`` dict of this architecture."""
        return {"model_type": "dinov3_convnext", "architectures": ["DINOv3ConvNextModel"],
                "depths": list(self.depths), "hidden_sizes": list(self.hidden_sizes),
                "layer_norm_eps": self.layer_norm_eps, "hidden_act": "gelu",
                "layer_scale_init_value": self.layer_scale_init_value,
                "num_channels": self.num_channels, "drop_path_rate": 0.0}

    @classmethod
    def from_hub_config(cls, cfg: dict[str, Any]) -> "ConvNeXtConfig":
        if cfg.get("model_type", "dinov3_convnext") != "dinov3_convnext":
            raise ValueError(f"config model_type {cfg.get('model_type')!r} is not dinov3_convnext")
        if cfg.get("hidden_act", "gelu") != "gelu":
            raise ValueError(f"unsupported hidden_act {cfg['hidden_act']!r} (only exact 'gelu')")
        return cls(depths=tuple(cfg["depths"]), hidden_sizes=tuple(cfg["hidden_sizes"]),
                   layer_norm_eps=cfg.get("layer_norm_eps", 1e-6),
                   layer_scale_init_value=cfg.get("layer_scale_init_value", 1e-6),
                   num_channels=cfg.get("num_channels", 3))


_SIZES = {
    "tiny": ((3, 3, 9, 3), (96, 192, 384, 768)),
    "small": ((3, 3, 27, 3), (96, 192, 384, 768)),
    "base": ((3, 3, 27, 3), (128, 256, 512, 1024)),
    "large": ((3, 3, 27, 3), (192, 384, 768, 1536)),
    "test": ((1, 1, 2, 1), (16, 32, 64, 128)),
}


def convnext_config(size: str) -> ConvNeXtConfig:
    """``"tiny" | "small" | "base" | "large"`` (DINOv3 releases) or ``"test"`` (tiny random)."""
    if size not in _SIZES:
        raise ValueError(f"unknown ConvNeXt size {size!r}; choose from {sorted(_SIZES)}")
    d, h = _SIZES[size]
    return ConvNeXtConfig(depths=d, hidden_sizes=h)


def stage_stride(stage: int) -> int:
    """Pixel stride of 1-based stage ``stage`` (4, 8, 16, 32)."""
    return 4 * 2 ** (stage - 1)


def _ln(eps, dtype, name, affine=True):
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, use_scale=affine, use_bias=affine, dtype=dtype,
                        name=name)


#: "conv": grouped lax.conv; "taps": 49 fused shifted multiply-adds; "pallas": a Pallas (Triton) kernel,
#: one program per (image, row, channel tile) (:mod:`dem_jax.inference.convnext_pallas`; inference only);
#: "mixed": conv in stages 1-2, taps in stages 3-4 (H200 run D: a taps fusion took 54 / 30 / 11 us on
#: the 64^2 / 32^2 / 16^2 maps of two 256-px images, its time growing with the map). Same params for all.
DEPTHWISE_IMPLS = ("conv", "taps", "pallas", "mixed")
#: "conv": the stem / downsample convs as lax.conv (cuDNN on GPU); "matmul": the same non-overlapping
#: patches as one reshape + matmul (no library call splitting the program's CUDA graphs). Same params.
DOWNSAMPLE_IMPLS = ("conv", "matmul")


class PatchConv(nn.Module):
    """Non-overlapping ``k x k`` / stride ``k`` conv (VALID) as reshape + matmul; params of ``nn.Conv``
    (``kernel [k, k, Cin, Cout]``, ``bias [Cout]``). ``__call__(x [B, H, W, Cin]) -> [B, H/k, W/k, Cout]``."""

    features: int
    size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        b, h, w, cin = x.shape
        k = self.size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        x = x.astype(self.dtype).reshape(b, h // k, k, w // k, k, cin).transpose(0, 1, 3, 2, 4, 5)
        y = x.reshape(b, h // k, w // k, k * k * cin) @ kernel.astype(self.dtype).reshape(k * k * cin, -1)
        return y + bias.astype(self.dtype)


class DepthwiseConv7(nn.Module):
    """7x7 depthwise conv (padding 3, bias), NHWC, as 49 shifted multiply-adds (``impl="taps"``) or the
    Pallas kernel (``impl="pallas"``, :func:`dem_jax.inference.convnext_pallas.dwconv`; no gradients).

    Same parameters as ``nn.Conv(C, (7, 7), feature_group_count=C)`` (``kernel [7, 7, 1, C]``,
    ``bias [C]``), so checkpoints are shared; XLA fuses the taps into one elementwise kernel, which on
    GPU avoids the grouped-convolution library call at small batch.
    ``__call__(x [B, H, W, C]) -> [B, H, W, C]``.
    """

    dim: int
    dtype: Any = jnp.float32
    impl: str = "taps"

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (7, 7, 1, self.dim))
        bias = self.param("bias", nn.initializers.zeros, (self.dim,))
        x = x.astype(self.dtype)
        if self.impl == "pallas":
            from dem_jax.inference.convnext_pallas import dwconv
            return dwconv(x, kernel.astype(self.dtype), bias.astype(self.dtype))
        k = kernel.astype(self.dtype)
        h, w = x.shape[1], x.shape[2]
        xp = jnp.pad(x, ((0, 0), (3, 3), (3, 3), (0, 0)))
        out = bias.astype(self.dtype)
        for i in range(7):
            for j in range(7):
                out = out + xp[:, i:i + h, j:j + w, :] * k[i, j, 0]
        return out


class ConvNeXtBlock(nn.Module):
    """dwconv7x7 -> LN -> Linear(C,4C) -> GELU(erf) -> Linear(4C,C) -> x gamma -> + residual. NHWC.

    ``depthwise``: ``"conv"`` (grouped ``lax.conv``), ``"taps"`` or ``"pallas"`` (:class:`DepthwiseConv7`);
    same params. ``folded``: the LN's scale / bias live in ``pointwise_conv1`` and gamma in
    ``pointwise_conv2`` (params of :func:`dem_jax.inference.convnext_fold.fold_convnext`; inference only).
    """

    dim: int
    eps: float
    gamma_init: float
    dtype: Any = jnp.float32
    depthwise: str = "conv"
    folded: bool = False

    @nn.compact
    def __call__(self, x):
        if self.depthwise in ("taps", "pallas"):
            h = DepthwiseConv7(self.dim, self.dtype, self.depthwise, name="depthwise_conv")(x)
        else:
            h = nn.Conv(self.dim, (7, 7), padding=((3, 3), (3, 3)), feature_group_count=self.dim,
                        dtype=self.dtype, name="depthwise_conv")(x)
        h = _ln(self.eps, self.dtype, "layer_norm", affine=not self.folded)(h)  # folded: affine in conv1
        h = nn.Dense(4 * self.dim, dtype=self.dtype, name="pointwise_conv1")(h)
        h = nn.gelu(h, approximate=False)
        h = nn.Dense(self.dim, dtype=self.dtype, name="pointwise_conv2")(h)
        if self.folded:
            return x + h
        gamma = self.param("gamma", nn.initializers.constant(self.gamma_init), (self.dim,))
        return x + h * gamma.astype(h.dtype)


class ConvNeXtStage(nn.Module):
    """Downsampling (stem: conv4x4/4 + LN; later: LN + conv2x2/2) then ``depth`` blocks. NHWC."""

    index: int
    config: ConvNeXtConfig
    dtype: Any = jnp.float32
    depthwise: str = "conv"
    downsample: str = "conv"
    folded: bool = False

    @nn.compact
    def __call__(self, x):
        c = self.config
        dw = ("conv" if self.index < 2 else "taps") if self.depthwise == "mixed" else self.depthwise
        dim, eps = c.hidden_sizes[self.index], c.layer_norm_eps
        k = 4 if self.index == 0 else 2
        if self.downsample == "matmul":
            conv = PatchConv(dim, k, self.dtype, name="downsample_conv")
        else:
            conv = nn.Conv(dim, (k, k), strides=(k, k), padding="VALID", dtype=self.dtype, name="downsample_conv")
        if self.index == 0:
            x = _ln(eps, self.dtype, "downsample_norm")(conv(x))
        else:
            x = conv(_ln(eps, self.dtype, "downsample_norm")(x))
        for j in range(c.depths[self.index]):
            x = ConvNeXtBlock(dim, eps, c.layer_scale_init_value, self.dtype, dw, self.folded,
                              name=f"layers_{j}")(x)
        return x


class ConvNeXt(nn.Module):
    """DINOv3 ConvNeXt.

    Attributes:
      config: the architecture. out_stage: 1-based stage whose (un-normalised) map is returned as
        tokens, or ``"final"``. return_all: return a dict with every stage map ``stages`` (list of
        ``[B, H_s, W_s, C_s]``) and ``last_hidden_state`` ``[B, 1 + N_4, C_4]`` (pooled token first,
        final LN applied), as transformers does. dtype: compute dtype (params stay float32).
      depthwise: implementation of the blocks' 7x7 depthwise convs, one of :data:`DEPTHWISE_IMPLS` (the
        Pallas ones are inference-only: no gradients). downsample: stem / downsample convs, one of
        :data:`DOWNSAMPLE_IMPLS`. Same params for every choice. folded: blocks without LN affine and gamma,
        for params from :func:`dem_jax.inference.convnext_fold.fold_convnext` (inference).
    ``__call__(x [B, H, W, 3] float in [0, 1]) -> tokens float32 [B, N, C]``.
    """

    config: ConvNeXtConfig
    out_stage: int | str = 3
    return_all: bool = False
    dtype: Any = jnp.float32
    depthwise: str = "conv"
    downsample: str = "conv"
    folded: bool = False

    @nn.compact
    def __call__(self, x):
        c = self.config
        if self.depthwise not in DEPTHWISE_IMPLS:
            raise ValueError(f"depthwise must be one of {DEPTHWISE_IMPLS}, got {self.depthwise!r}")
        if self.downsample not in DOWNSAMPLE_IMPLS:
            raise ValueError(f"downsample must be one of {DOWNSAMPLE_IMPLS}, got {self.downsample!r}")
        if x.ndim != 4 or x.shape[-1] != c.num_channels:
            raise ValueError(f"ConvNeXt expects [B, H, W, {c.num_channels}] images, got {x.shape}")
        final = self.out_stage == "final"
        if not final and self.out_stage not in range(1, c.num_stages + 1):
            raise ValueError(f"out_stage must be 1..{c.num_stages} or 'final', got {self.out_stage!r}")
        mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
        std = jnp.asarray(IMAGENET_STD, jnp.float32)
        h = ((x.astype(jnp.float32) - mean) / std).astype(self.dtype)
        # All stages and the final norm are built at init so every checkpoint tensor exists.
        run_all = final or self.return_all or self.is_initializing()
        last = c.num_stages if run_all else self.out_stage
        maps = []
        for k in range(last):
            h = ConvNeXtStage(k, c, self.dtype, self.depthwise, self.downsample, self.folded,
                              name=f"stages_{k}")(h)
            maps.append(h)
        norm = None
        if run_all:
            b, hh, ww, ch = h.shape
            tokens = jnp.concatenate([h.mean(axis=(1, 2))[:, None], h.reshape(b, hh * ww, ch)], 1)
            norm = _ln(c.layer_norm_eps, self.dtype, "layer_norm")(tokens).astype(jnp.float32)
        if self.return_all:
            return {"stages": [m.astype(jnp.float32) for m in maps], "last_hidden_state": norm}
        if final:
            return norm[:, 1:]
        m = maps[self.out_stage - 1]
        b, hh, ww, ch = m.shape
        return m.reshape(b, hh * ww, ch).astype(jnp.float32)


def convnext_rules(config: ConvNeXtConfig) -> list[Rule]:
    """Hub key <-> flax path rules (hub names of ``DINOv3ConvNextModel.save_pretrained``)."""
    rules: list[Rule] = []
    for k, depth in enumerate(config.depths):
        s, p = f"stages.{k}", (f"stages_{k}",)
        conv_i, norm_i = (0, 1) if k == 0 else (1, 0)
        rules += conv_rules(f"{s}.downsample_layers.{conv_i}", p + ("downsample_conv",))
        rules += norm_rules(f"{s}.downsample_layers.{norm_i}", p + ("downsample_norm",))
        for j in range(depth):
            hub, q = f"{s}.layers.{j}", p + (f"layers_{j}",)
            rules += conv_rules(f"{hub}.depthwise_conv", q + ("depthwise_conv",))
            rules += norm_rules(f"{hub}.layer_norm", q + ("layer_norm",))
            rules += dense_rules(f"{hub}.pointwise_conv1", q + ("pointwise_conv1",))
            rules += dense_rules(f"{hub}.pointwise_conv2", q + ("pointwise_conv2",))
            rules.append((f"{hub}.gamma", q + ("gamma",), "id"))
    rules += norm_rules("layer_norm", ("layer_norm",))
    return rules
