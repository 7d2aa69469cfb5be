"""MeanFlow objective and sampler (reference dem/head/meanflow.py).

Conventions: ``z_t = (1 - t) x + t eps`` (t = 0 data, t = 1 noise), ``v = eps - x`` and the MeanFlow
identity ``u(z, r, t) = v - (t - r) du/dt``. ``apply_fn(params, z, r, t, cond, return_hidden=False)``
is the head's velocity ``u [B, H, A]`` (float32), with ``return_hidden=True`` returning ``(u, mid)``,
``mid [B, H, d]``; ``cond`` is any pytree the head closes over (e.g. a prebuilt ``(ctx, mask)``).
Actions are in normalised units.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class MeanFlowConfig:
    """Objective hyper-parameters (reference defaults; DEM sets dispersive_weight = 0.25)."""
    ratio_r_eq_t: float = 0.5
    mu: float = -0.4
    sigma: float = 1.0
    p: float = 0.5
    c: float = 1e-3
    dispersive_weight: float = 0.25
    dispersive_tau: float = 0.5


def sample_rt(rng: jax.Array, batch: int, cfg: MeanFlowConfig) -> tuple[jax.Array, jax.Array]:
    """Logit-normal(mu, sigma) times sorted so that r <= t; r = t with probability ``ratio_r_eq_t``.

    Returns (r [B], t [B]) float32 in (0, 1).
    """
    k_n, k_eq = jax.random.split(rng)
    rt = jax.nn.sigmoid(jax.random.normal(k_n, (batch, 2)) * cfg.sigma + cfg.mu)
    t = rt.max(axis=1)
    r = rt.min(axis=1)
    r = jnp.where(jax.random.uniform(k_eq, (batch,)) < cfg.ratio_r_eq_t, t, r)
    return r, t


def meanflow_target(v: jax.Array, r: jax.Array, t: jax.Array, dudt: jax.Array) -> jax.Array:
    """Stop-gradient regression target ``v - (t - r) du/dt``; v/dudt [B, H, A], r/t [B]."""
    return jax.lax.stop_gradient(v - (t - r)[:, None, None] * dudt)


def dispersive_loss(mid: jax.Array, tau: float) -> jax.Array:
    """``log mean_ij exp(-||f_i - f_j||^2 / tau)`` with ``f = l2norm(mean_H(mid))``, diagonal included.

    D2 is built from squared differences (no sqrt), so the gradient is finite at the zero diagonal.
    mid [B, H, d] -> scalar.
    """
    f = mid.astype(jnp.float32).mean(axis=1)
    f = f / jnp.maximum(jnp.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    d2 = jnp.square(f[:, None, :] - f[None, :, :]).sum(-1)
    n = d2.size
    return jax.nn.logsumexp(-d2 / tau) - jnp.log(float(n))


def _per_sample_mse(err2: jax.Array, action_mask: jax.Array | None) -> jax.Array:
    """Mean over (H, A) of err2 [B, H, A]; with action_mask [B, H] only over valid steps."""
    if action_mask is None:
        return err2.mean(axis=(1, 2))
    m = action_mask.astype(err2.dtype)[:, :, None]
    denom = jnp.maximum(m.sum(axis=(1, 2)) * err2.shape[-1], 1.0)
    return (err2 * m).sum(axis=(1, 2)) / denom


def meanflow_loss(apply_fn: Callable, params: Any, x: jax.Array, cond: Any, rng: jax.Array,
                  cfg: MeanFlowConfig = MeanFlowConfig(), action_mask: jax.Array | None = None
                  ) -> tuple[jax.Array, dict]:
    """MeanFlow loss of the head on normalised actions ``x [B, H, A]``.

    One ``jax.jvp`` of the head in (z, r, t) with tangents (v, 0, 1); the parameters get their
    gradient through the primal u. Per-sample ``sq = mean_{H,A}(u - sg(u_tgt))^2``, adaptive weight
    ``w = sg(sq + c)^-p`` and ``loss = mean(w sq) / max(mean(w), 1e-8)``. With dispersive_weight > 0,
    ``loss += weight * dispersive_loss(mid)`` where mid is the head's hidden state after block
    ``depth // 2`` at the same (z, r, t) (returned by the same primal pass as u).
    Returns (loss, aux) with aux keys ``raw_mse``, ``loss_mf`` and ``disp`` (iff weight > 0).
    """
    x = x.astype(jnp.float32)
    b = x.shape[0]
    k_eps, k_rt = jax.random.split(rng)
    eps = jax.random.normal(k_eps, x.shape, jnp.float32)
    r, t = sample_rt(k_rt, b, cfg)
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    v = eps - x
    use_disp = cfg.dispersive_weight > 0

    def f(z_, r_, t_):
        if use_disp:
            u_, mid_ = apply_fn(params, z_, r_, t_, cond, return_hidden=True)
            return u_, mid_
        return apply_fn(params, z_, r_, t_, cond), None

    u, dudt, mid = jax.jvp(f, (z, r, t), (v, jnp.zeros_like(r), jnp.ones_like(t)), has_aux=True)
    u_tgt = meanflow_target(v, r, t, dudt)
    sq = _per_sample_mse(jnp.square(u - u_tgt), action_mask)
    w = jax.lax.stop_gradient(jnp.power(sq + cfg.c, -cfg.p))
    loss_mf = jnp.mean(w * sq) / jnp.maximum(jnp.mean(w), 1e-8)
    aux = {"raw_mse": jnp.mean(sq), "loss_mf": loss_mf}
    loss = loss_mf
    if use_disp:
        disp = dispersive_loss(mid, cfg.dispersive_tau)
        aux["disp"] = disp
        loss = loss + cfg.dispersive_weight * disp
    return loss, aux


def sample_times(nfe: int) -> list[tuple[float, float]]:
    """``(r, t)`` of each sampler step: ``ts = linspace(1, 0, nfe + 1)``, step i goes t=ts[i] -> r=ts[i+1]."""
    ts = [1.0 - i / nfe for i in range(nfe + 1)]
    return [(ts[i + 1], ts[i]) for i in range(nfe)]


def sample(apply_fn: Callable, params: Any, cond: Any, shape: tuple[int, int, int],
           rng: jax.Array | None = None, z0: jax.Array | None = None, nfe: int = 1,
           pass_step: bool = False) -> jax.Array:
    """Integrate from noise (t = 1) to data (t = 0) in ``nfe`` average-velocity steps.

    ``z <- z - (t - r) u(z, r, t)`` over ``ts = linspace(1, 0, nfe + 1)``; nfe = 1 is
    ``a = eps - u(eps, 0, 1)``. shape = (B, H, A); ``z0 [B, H, A]`` overrides the noise draw.
    Returns normalised actions [B, H, A] float32 (not clipped). ``pass_step``: call
    ``apply_fn(..., step=i)`` with the step index (for per-step precomputed inputs).
    """
    if nfe < 1:
        raise ValueError(f"nfe must be >= 1, got {nfe}")
    if z0 is None:
        if rng is None:
            raise ValueError("sample needs rng or z0")
        z = jax.random.normal(rng, shape, jnp.float32)
    else:
        if tuple(z0.shape) != tuple(shape):
            raise ValueError(f"z0 has shape {tuple(z0.shape)}, expected {tuple(shape)}")
        z = z0.astype(jnp.float32)
    b = shape[0]
    for i, (r0, t0) in enumerate(sample_times(nfe)):
        t = jnp.full((b,), t0, jnp.float32)
        r = jnp.full((b,), r0, jnp.float32)
        kw = {"step": i} if pass_step else {}
        z = z - (t0 - r0) * apply_fn(params, z, r, t, cond, **kw)
    return z
