"""Fold each ConvNeXt block's LayerNorm affine and layer-scale gamma into its two pointwise matmuls.

Inference only: the weights are fixed, so per block

    LN(h) = n * s + b                       (n: the normalised map, s / b: LN scale / bias [C])
    W1' = diag(s) W1,   c1' = b W1 + c1     (pointwise_conv1: kernel [C, 4C], bias [4C])
    W2' = W2 diag(g),   c2' = c2 * g        (pointwise_conv2: kernel [4C, C], bias [C]; g: gamma [C])

give the same block output ``x + gamma * (W2 GELU(W1 LN(h)) + c2)`` with two fewer elementwise
steps per block, and (gamma gone) the residual add can follow the second matmul directly. The folded
params drive a module built with ``folded=True`` (:class:`dem_jax.vision.convnext.ConvNeXt`); the
downsample norms, the stem and the final norm are unchanged. Computed in float32 at HIGHEST matmul
precision, before any cast to the compute dtype.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _fold_block(p: dict) -> dict:
    """One block's params (``depthwise_conv``, ``layer_norm``, ``pointwise_conv1/2``, ``gamma``) ->
    folded params (no ``layer_norm`` entry, no ``gamma``)."""
    s = jnp.asarray(p["layer_norm"]["scale"], jnp.float32)
    b = jnp.asarray(p["layer_norm"]["bias"], jnp.float32)
    g = jnp.asarray(p["gamma"], jnp.float32)
    w1 = jnp.asarray(p["pointwise_conv1"]["kernel"], jnp.float32)
    c1 = jnp.asarray(p["pointwise_conv1"]["bias"], jnp.float32)
    w2 = jnp.asarray(p["pointwise_conv2"]["kernel"], jnp.float32)
    c2 = jnp.asarray(p["pointwise_conv2"]["bias"], jnp.float32)
    out = {k: v for k, v in p.items() if k not in ("layer_norm", "gamma", "pointwise_conv1", "pointwise_conv2")}
    out["pointwise_conv1"] = {"kernel": s[:, None] * w1,
                              "bias": jnp.matmul(b, w1, precision=jax.lax.Precision.HIGHEST) + c1}
    out["pointwise_conv2"] = {"kernel": w2 * g[None, :], "bias": c2 * g}
    return out


def fold_convnext(params: dict) -> dict:
    """ConvNeXt params (the tree of ``ConvNeXt.init`` / a loaded checkpoint) -> params of the same
    network built with ``folded=True``. Raises ``ValueError`` on a tree that is not an unfolded ConvNeXt."""
    stages = sorted(k for k in params if k.startswith("stages_"))
    if not stages:
        raise ValueError(f"not ConvNeXt params: no stages_* entries in {sorted(params)}")
    out = dict(params)
    for st in stages:
        sp = dict(params[st])
        for name, blk in params[st].items():
            if not name.startswith("layers_"):
                continue
            missing = {"layer_norm", "gamma", "pointwise_conv1", "pointwise_conv2"} - set(blk)
            if missing or "scale" not in blk["layer_norm"]:
                raise ValueError(f"{st}/{name} is already folded or incomplete (missing {sorted(missing)})")
            sp[name] = _fold_block(blk)
        out[st] = sp
    return out
