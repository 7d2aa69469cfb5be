"""Pallas (Triton) kernels for the ConvNeXt block at inference: fewer, larger GPU kernels.

The XLA lowering of one ConvNeXt block (7x7 depthwise conv -> LN -> Linear(C, 4C) -> GELU -> Linear(4C, C)
-> x gamma -> + residual) at batch 1 is ~7 small kernels; the run C profile (docs/performance.md) put
0.55 ms in the depthwise convs and 0.5 ms in separate elementwise kernels. These kernels do the block in
three:

* :func:`dwconv_ln`: the 7x7 depthwise conv + bias + LayerNorm; one program per output image row, which
  reads its 7 input rows (from L1/L2) for the 49 taps, accumulates in float32 and normalises over C.
* :func:`matmul_bias_gelu`: ``gelu_erf(x @ w + b)`` with the GELU in the matmul epilogue.
* :func:`matmul_bias_scale_residual`: ``res + (h @ w + b) * gamma`` in the matmul epilogue.

Off the GPU the same kernels run in Pallas' interpreter (slow; used by the tests to check the numbers
against the XLA path). Shapes: map widths W and channel counts C must be powers of two (Triton tensors;
DINOv3 ConvNeXt at 256 px: W = 64 / 32 / 16, C = 128 / 256 / 512); any batch and height.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

# Abramowitz & Stegun 7.1.26 (|error| <= 1.5e-7): the Triton lowering has no erf primitive.
_P = 0.3275911
_A = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def _interpret() -> bool:
    return jax.default_backend() != "gpu"


def _params(num_warps: int = 4, num_stages: int = 3):
    return plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)


def erf(x: jax.Array) -> jax.Array:
    """float32 erf from exp only (max abs error 1.5e-7), usable inside Triton kernels."""
    ax = jnp.abs(x)
    t = 1.0 / (1.0 + _P * ax)
    poly = t * (_A[0] + t * (_A[1] + t * (_A[2] + t * (_A[3] + t * _A[4]))))
    y = 1.0 - poly * jnp.exp(-ax * ax)
    return jnp.where(x < 0, -y, y)


def gelu_erf(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU in float32: ``x * (1 + erf(x / sqrt 2)) / 2``."""
    return 0.5 * x * (1.0 + erf(x * 0.7071067811865476))


# ----------------------------------------------------------------------------------------- dwconv + LN
def _dw_ln_kernel(x_ref, w_ref, b_ref, s_ref, t_ref, o_ref, *, width: int, eps: float):
    # x_ref [B, H+6, W+6, C] (zero-padded), w_ref [49, C], b/s/t [C], o_ref [B, H, W, C]
    b, r = pl.program_id(0), pl.program_id(1)
    acc = jnp.zeros((width, x_ref.shape[-1]), jnp.float32) + b_ref[...].astype(jnp.float32)[None, :]
    for dy in range(7):
        for dx in range(7):
            tile = x_ref[b, r + dy, pl.ds(dx, width), :].astype(jnp.float32)
            acc = acc + tile * w_ref[dy * 7 + dx, :].astype(jnp.float32)[None, :]
    mean = jnp.mean(acc, axis=1, keepdims=True)
    d = acc - mean
    var = jnp.mean(d * d, axis=1, keepdims=True)
    y = d * jax.lax.rsqrt(var + eps)
    y = y * s_ref[...].astype(jnp.float32)[None, :] + t_ref[...].astype(jnp.float32)[None, :]
    o_ref[b, r, :, :] = y.astype(o_ref.dtype)


def dwconv_ln(x: jax.Array, kernel: jax.Array, bias: jax.Array, ln_scale: jax.Array, ln_bias: jax.Array,
              eps: float, out_dtype=None) -> jax.Array:
    """LayerNorm_C(depthwise_conv7x7(x) + bias), NHWC, padding 3.

    x [B, H, W, C]; kernel [7, 7, 1, C] (flax depthwise ``Conv`` layout); bias, ln_scale, ln_bias [C].
    -> [B, H, W, C] in ``out_dtype`` (default x.dtype); float32 accumulation and statistics.
    """
    bsz, h, w, c = x.shape
    if not (_is_pow2(w) and _is_pow2(c)):
        raise ValueError(f"dwconv_ln needs power-of-two width and channels, got W={w}, C={c}")
    if kernel.shape != (7, 7, 1, c):
        raise ValueError(f"depthwise kernel must be [7, 7, 1, {c}], got {kernel.shape}")
    xp = jnp.pad(x, ((0, 0), (3, 3), (3, 3), (0, 0)))
    return pl.pallas_call(
        functools.partial(_dw_ln_kernel, width=w, eps=float(eps)),
        out_shape=jax.ShapeDtypeStruct((bsz, h, w, c), out_dtype or x.dtype),
        grid=(bsz, h),
        compiler_params=_params(num_warps=4, num_stages=1),
        interpret=_interpret(),
        name="convnext_dwconv_ln",
    )(xp, kernel.reshape(49, c), bias, ln_scale, ln_bias)


# ----------------------------------------------------------------------------------------- matmuls
def _blocks(m: int, n: int, k: int) -> tuple[int, int, int]:
    """(BM, BN, BK) for an [m, k] x [k, n] product: 64 x 128 tiles, narrower where that leaves < 64 programs."""
    bm, bn, bk = min(64, m), min(128, n), min(64, k)
    if (m // bm) * (n // bn) < 64 and bn > 64:
        bn = 64
    return bm, bn, bk


def _mm_kernel(*refs, bk: int, epilogue: str):
    if epilogue == "gelu":
        x_ref, w_ref, b_ref, o_ref = refs
    else:
        x_ref, w_ref, b_ref, g_ref, r_ref, o_ref = refs
    bm, kdim = x_ref.shape
    bn = w_ref.shape[1]

    def body(i, acc):
        xs = x_ref[:, pl.ds(i * bk, bk)]
        ws = w_ref[pl.ds(i * bk, bk), :]
        return acc + jnp.dot(xs, ws, preferred_element_type=jnp.float32)

    acc = jax.lax.fori_loop(0, kdim // bk, body, jnp.zeros((bm, bn), jnp.float32))
    acc = acc + b_ref[...].astype(jnp.float32)[None, :]
    if epilogue == "gelu":
        out = gelu_erf(acc)
    else:
        out = r_ref[...].astype(jnp.float32) + acc * g_ref[...].astype(jnp.float32)[None, :]
    o_ref[...] = out.astype(o_ref.dtype)


def _matmul(x, w, b, extra, epilogue: str, out_dtype):
    m0, k = x.shape
    n = w.shape[1]
    if w.shape[0] != k or b.shape != (n,):
        raise ValueError(f"matmul shapes: x {x.shape}, w {w.shape}, b {b.shape}")
    if not (_is_pow2(k) and _is_pow2(n)):
        raise ValueError(f"fused matmul needs power-of-two K and N, got K={k}, N={n}")
    bm, bn, bk = _blocks(m0, n, k)
    pad = -m0 % bm
    if pad:  # rows padded to a whole tile (sliced off below)
        x = jnp.pad(x, ((0, pad), (0, 0)))
        extra = [jnp.pad(e, ((0, pad), (0, 0))) if e.ndim == 2 else e for e in extra]
    m = m0 + pad
    specs = [pl.BlockSpec((bm, k), lambda i, j: (i, 0)), pl.BlockSpec((k, bn), lambda i, j: (0, j)),
             pl.BlockSpec((bn,), lambda i, j: (j,))]
    if epilogue == "residual":
        specs += [pl.BlockSpec((bn,), lambda i, j: (j,)), pl.BlockSpec((bm, bn), lambda i, j: (i, j))]
    out = pl.pallas_call(
        functools.partial(_mm_kernel, bk=bk, epilogue=epilogue),
        out_shape=jax.ShapeDtypeStruct((m, n), out_dtype or x.dtype),
        grid=(m // bm, n // bn),
        in_specs=specs,
        out_specs=pl.BlockSpec((bm, bn), lambda i, j: (i, j)),
        compiler_params=_params(num_warps=4, num_stages=3),
        interpret=_interpret(),
        name=f"convnext_matmul_{epilogue}",
    )(x, w, b, *extra)
    return out[:m0] if pad else out


def matmul_bias_gelu(x: jax.Array, w: jax.Array, b: jax.Array, out_dtype=None) -> jax.Array:
    """``gelu_erf(x @ w + b)``: x [M, K], w [K, N], b [N] -> [M, N]; float32 accumulation."""
    return _matmul(x, w, b, [], "gelu", out_dtype)


def matmul_bias_scale_residual(h: jax.Array, w: jax.Array, b: jax.Array, gamma: jax.Array, res: jax.Array,
                               out_dtype=None) -> jax.Array:
    """``res + (h @ w + b) * gamma``: h [M, K], w [K, N], b / gamma [N], res [M, N] -> [M, N]."""
    if res.shape != (h.shape[0], w.shape[1]):
        raise ValueError(f"residual must be [{h.shape[0]}, {w.shape[1]}], got {res.shape}")
    return _matmul(h, w, b, [gamma, res], "residual", out_dtype or res.dtype)
