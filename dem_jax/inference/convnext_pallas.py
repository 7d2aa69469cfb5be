"""Pallas (Triton) kernel for the ConvNeXt 7x7 depthwise conv at inference.

XLA's 49-tap fusion (``depthwise="taps"``) re-reads its input from L2 for every tap: on an H200 (run D,
docs/performance.md) it costs 54 us per block at stage 1 (a 2 x 64 x 64 x 128 map) and 11 us at stage 3.
:func:`dwconv` computes the same conv + bias with one program per (image, output row, channel tile): a
program keeps a ``[W, TC]`` float32 accumulator of ~2048 elements in registers and reads its 7 input rows'
shifted windows through L1, so each input element comes from L2 about 7 times instead of 49.

Run D's first version (one program per image row over all C channels, LayerNorm fused) was slower than
XLA (+53 us per block): only B x H programs (32 at stage 3) and an 8192-element accumulator per program.

Off the GPU the kernel runs in Pallas' interpreter (slow; the tests check it against the XLA path).
Shapes: the map width W and channel count C must be powers of two (Triton tensors; DINOv3 ConvNeXt at
256 px: W = 64 / 32 / 16, C = 128 / 256 / 512); any batch and height.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

#: float32 accumulator elements per program (W x TC)
TILE_ELEMS = 2048


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def channel_tile(width: int, channels: int) -> int:
    """Channels per program: ``TILE_ELEMS / W``, at least 16 (a Triton minimum) and at most C."""
    return max(16, min(channels, TILE_ELEMS // width))


def _dw_kernel(x_ref, w_ref, b_ref, o_ref, *, width: int, tc: int):
    # x_ref [B, H+6, W+6, C] zero-padded, w_ref [49, C], b_ref [C], o_ref [B, H, W, C] (whole arrays)
    b, r, j = pl.program_id(0), pl.program_id(1), pl.program_id(2)
    cs = pl.ds(j * tc, tc)
    acc = jnp.zeros((width, tc), jnp.float32) + b_ref[cs].astype(jnp.float32)[None, :]
    for dy in range(7):
        for dx in range(7):
            tile = x_ref[b, r + dy, pl.ds(dx, width), cs].astype(jnp.float32)
            acc = acc + tile * w_ref[dy * 7 + dx, cs].astype(jnp.float32)[None, :]
    o_ref[b, r, :, cs] = acc.astype(o_ref.dtype)


def dwconv(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """7x7 depthwise conv + bias, NHWC, padding 3 (float32 accumulation).

    x [B, H, W, C]; kernel [7, 7, 1, C] (flax depthwise ``Conv`` layout); bias [C] -> [B, H, W, C], x.dtype.
    """
    bsz, h, w, c = x.shape
    if not (_is_pow2(w) and _is_pow2(c)):
        raise ValueError(f"Pallas dwconv needs a power-of-two map width and channel count, got W={w}, C={c}")
    if kernel.shape != (7, 7, 1, c) or bias.shape != (c,):
        raise ValueError(f"depthwise kernel must be [7, 7, 1, {c}] and bias [{c}], got {kernel.shape}, {bias.shape}")
    tc = channel_tile(w, c)
    xp = jnp.pad(x, ((0, 0), (3, 3), (3, 3), (0, 0)))
    return pl.pallas_call(
        functools.partial(_dw_kernel, width=w, tc=tc),
        out_shape=jax.ShapeDtypeStruct(x.shape, x.dtype),
        grid=(bsz, h, c // tc),
        compiler_params=plgpu.CompilerParams(num_warps=4, num_stages=1),
        interpret=jax.default_backend() != "gpu",
        name="convnext_dwconv7",
    )(xp, kernel.reshape(49, c).astype(x.dtype), bias.astype(x.dtype))
