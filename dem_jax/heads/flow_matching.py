"""Flow-matching baseline head objective and 10-step Euler sampler (pi0-style), on the DEM token transformer.

Same conventions as :mod:`dem_jax.heads.meanflow`: ``z_t = (1 - t) x + t eps`` (t = 0 data, t = 1 noise),
velocity ``v = eps - x``. The head ``apply_fn(params, z, r, t, cond) -> [B, H, A]`` is the MeanFlow token
transformer queried at ``r = t`` (the instantaneous velocity). Actions are in normalised units.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class FlowMatchingConfig:
    """``t ~ Beta(beta_a, beta_b)`` mapped to ``[t_min, 1]`` for training (pi0: Beta(1.5, 1)); ``num_steps``
    Euler steps at sampling time (paper ablation: 10)."""
    beta_a: float = 1.5
    beta_b: float = 1.0
    t_min: float = 1e-3
    num_steps: int = 10


def masked_mean(err: jax.Array, action_mask: jax.Array | None) -> jax.Array:
    """Per-sample mean over (H, A) of ``err [B, H, A]``; with ``action_mask [B, H]`` over valid steps only."""
    if action_mask is None:
        return err.mean(axis=(1, 2))
    m = action_mask.astype(err.dtype)[:, :, None]
    return (err * m).sum(axis=(1, 2)) / jnp.maximum(m.sum(axis=(1, 2)) * err.shape[-1], 1.0)


def flow_matching_loss(apply_fn: Callable, params: Any, x: jax.Array, cond: Any, rng: jax.Array,
                       cfg: FlowMatchingConfig = FlowMatchingConfig(),
                       action_mask: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """``mean_B mean_{H,A} (u(z_t, t, t) - (eps - x))^2`` for ``x [B, H, A]``. Returns (loss, {"raw_mse"})."""
    x = x.astype(jnp.float32)
    k_eps, k_t = jax.random.split(rng)
    eps = jax.random.normal(k_eps, x.shape, jnp.float32)
    t = jax.random.beta(k_t, cfg.beta_a, cfg.beta_b, (x.shape[0],)).astype(jnp.float32)
    t = cfg.t_min + (1.0 - cfg.t_min) * t
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    u = apply_fn(params, z, t, t, cond)
    loss = masked_mean(jnp.square(u - (eps - x)), action_mask).mean()
    return loss, {"raw_mse": loss}


def flow_matching_sample(apply_fn: Callable, params: Any, cond: Any, shape: tuple[int, int, int],
                         rng: jax.Array | None = None, z0: jax.Array | None = None,
                         num_steps: int = 10) -> jax.Array:
    """Euler-integrate ``dz/dt = u(z, t, t)`` from t = 1 (noise ``z0`` or N(0, I)) to t = 0 in ``num_steps``.

    shape = (B, H, A). Returns normalised actions [B, H, A] float32.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    z = _initial_noise(shape, rng, z0)
    b = shape[0]
    dt = 1.0 / num_steps

    def body(i, z):
        t = jnp.full((b,), 1.0 - i * dt, jnp.float32)
        return z - dt * apply_fn(params, z, t, t, cond)

    return jax.lax.fori_loop(0, num_steps, body, z)


def _initial_noise(shape, rng, z0):
    if z0 is None:
        if rng is None:
            raise ValueError("sampling needs rng or z0")
        return jax.random.normal(rng, shape, jnp.float32)
    if tuple(z0.shape) != tuple(shape):
        raise ValueError(f"z0 has shape {tuple(z0.shape)}, expected {tuple(shape)}")
    return z0.astype(jnp.float32)
