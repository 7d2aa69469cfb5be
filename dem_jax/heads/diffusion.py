"""Diffusion Policy baseline head: DDPM epsilon-prediction training, DDIM sampling in 16 denoising steps.

The denoiser is the DEM token transformer ``apply_fn(params, z, r, t, cond) -> eps_hat [B, H, A]`` queried at
``r = t = k / K`` for the discrete timestep ``k in [0, K)`` (K = ``num_train_timesteps``). The noise schedule is
Diffusion Policy's ``squaredcos_cap_v2`` (Nichol & Dhariwal cosine, betas clipped at 0.999). Actions are in
normalised units; the sampler does not clip.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.heads.flow_matching import _initial_noise, masked_mean


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """K training timesteps (Diffusion Policy default 100) and the number of DDIM steps at inference (16)."""
    num_train_timesteps: int = 100
    num_steps: int = 16


def alphas_cumprod(num_train_timesteps: int) -> np.ndarray:
    """``squaredcos_cap_v2`` cumulative alpha products ``[K]`` float64."""
    k = num_train_timesteps

    def abar(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.array([min(1 - abar((i + 1) / k) / abar(i / k), 0.999) for i in range(k)])
    return np.cumprod(1.0 - betas)


def diffusion_loss(apply_fn: Callable, params: Any, x: jax.Array, cond: Any, rng: jax.Array,
                   cfg: DiffusionConfig = DiffusionConfig(),
                   action_mask: jax.Array | None = None) -> tuple[jax.Array, dict]:
    """``mean (eps_hat(sqrt(abar_k) x + sqrt(1 - abar_k) eps, k) - eps)^2`` with ``k ~ U{0..K-1}``."""
    x = x.astype(jnp.float32)
    b = x.shape[0]
    k_eps, k_k = jax.random.split(rng)
    eps = jax.random.normal(k_eps, x.shape, jnp.float32)
    k = jax.random.randint(k_k, (b,), 0, cfg.num_train_timesteps)
    abar = jnp.asarray(alphas_cumprod(cfg.num_train_timesteps), jnp.float32)[k][:, None, None]
    z = jnp.sqrt(abar) * x + jnp.sqrt(1 - abar) * eps
    t = k.astype(jnp.float32) / cfg.num_train_timesteps
    loss = masked_mean(jnp.square(apply_fn(params, z, t, t, cond) - eps), action_mask).mean()
    return loss, {"raw_mse": loss}


def diffusion_sample(apply_fn: Callable, params: Any, cond: Any, shape: tuple[int, int, int],
                     rng: jax.Array | None = None, z0: jax.Array | None = None,
                     num_steps: int = 16, num_train_timesteps: int = 100) -> jax.Array:
    """Deterministic DDIM (eta = 0) from ``z0`` (or N(0, I)) over ``num_steps`` evenly spaced timesteps."""
    if not 1 <= num_steps <= num_train_timesteps:
        raise ValueError(f"num_steps={num_steps} must be in [1, num_train_timesteps={num_train_timesteps}]")
    z = _initial_noise(shape, rng, z0)
    b = shape[0]
    abar = alphas_cumprod(num_train_timesteps)
    ratio = num_train_timesteps // num_steps
    ks = (np.arange(num_steps) * ratio)[::-1]  # diffusers "leading" spacing
    for i, k in enumerate(ks):
        a_t = float(abar[k])
        a_prev = float(abar[ks[i + 1]]) if i + 1 < len(ks) else 1.0
        t = jnp.full((b,), k / num_train_timesteps, jnp.float32)
        eps_hat = apply_fn(params, z, t, t, cond)
        x0 = (z - math.sqrt(1 - a_t) * eps_hat) / math.sqrt(a_t)
        z = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps_hat
    return z
