"""ACT-style baseline head: one forward pass regresses the whole action chunk (L1 loss).

The DEM token transformer is queried with a zero action input (its learned per-step ``pos`` embeddings act as
the chunk queries) and fixed ``r = t = 0``: ``a_hat = apply_fn(params, 0, 0, 0, cond) [B, H, A]``. ACT's CVAE
style latent is not modelled (ACT itself uses the prior mean z = 0 at inference). Normalised action units.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from dem_jax.heads.flow_matching import masked_mean


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """``loss = "l1"`` (ACT) or ``"l2"``."""
    loss: str = "l1"


def _predict(apply_fn, params, cond, shape):
    b = shape[0]
    zeros_t = jnp.zeros((b,), jnp.float32)
    return apply_fn(params, jnp.zeros(shape, jnp.float32), zeros_t, zeros_t, cond)


def act_loss(apply_fn: Callable, params: Any, x: jax.Array, cond: Any, rng: jax.Array,
             cfg: ACTConfig = ACTConfig(), action_mask: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """L1 (or L2) between the one-pass prediction and ``x [B, H, A]``; ``rng`` is unused (deterministic)."""
    if cfg.loss not in ("l1", "l2"):
        raise ValueError(f"ACTConfig.loss must be 'l1' or 'l2', got {cfg.loss!r}")
    x = x.astype(jnp.float32)
    err = _predict(apply_fn, params, cond, x.shape) - x
    per = masked_mean(jnp.abs(err) if cfg.loss == "l1" else jnp.square(err), action_mask)
    raw_mse = masked_mean(jnp.square(err), action_mask).mean()
    return per.mean(), {"raw_mse": raw_mse}


def act_sample(apply_fn: Callable, params: Any, cond: Any, shape: tuple[int, int, int],
               rng: jax.Array | None = None, z0: jax.Array | None = None) -> jax.Array:
    """One pass: normalised actions [B, H, A]; ``rng``/``z0`` are accepted for API symmetry and ignored."""
    return _predict(apply_fn, params, cond, shape)
