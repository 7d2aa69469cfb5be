"""Baseline heads (flow matching, Diffusion Policy, ACT) on the DEM token transformer."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax.heads import head_apply_fn
from dem_jax.heads.act import ACTConfig, act_loss, act_sample
from dem_jax.heads.diffusion import DiffusionConfig, alphas_cumprod, diffusion_loss, diffusion_sample
from dem_jax.heads.flow_matching import FlowMatchingConfig, flow_matching_loss, flow_matching_sample
from dem_jax.heads.transformer import TokenTransformer, init_head

B, H, A = 3, 4, 12


@pytest.fixture(scope="module")
def head():
    m = TokenTransformer(vis_dim=8, lang_dim=4, proprio_dim=16, action_dim=A, chunk=H, dim=32, depth=1, heads=2)
    params = init_head(m, jax.random.PRNGKey(0))
    # open the zero-initialised output and gates so the head is not identically 0
    params = jax.tree_util.tree_map_with_path(
        lambda p, x: jax.random.normal(jax.random.PRNGKey(len(str(p))), x.shape) * 0.1
        if ("out" in str(p) or "gate" in str(p) or "ada" in str(p)) else x, params)
    ctx, mask = m.apply(params, jnp.ones((B, 5, 8)), jnp.ones((B, 2, 4)), None, jnp.ones((B, 16)),
                        method=TokenTransformer.build_ctx)
    return head_apply_fn(m), params, (ctx, mask)


def _loss_grad(loss, apply_fn, params, cond, **kw):
    x = jax.random.normal(jax.random.PRNGKey(1), (B, H, A))
    (val, aux), g = jax.jit(jax.value_and_grad(
        lambda p: loss(apply_fn, p, x, cond, jax.random.PRNGKey(2), **kw), has_aux=True))(params)
    return val, aux, g


@pytest.mark.parametrize("loss,cfg", [(flow_matching_loss, FlowMatchingConfig()), (diffusion_loss, DiffusionConfig()),
                                      (act_loss, ACTConfig())])
def test_losses_are_finite_with_nonzero_grads(head, loss, cfg):
    apply_fn, params, cond = head
    val, aux, g = _loss_grad(loss, apply_fn, params, cond, cfg=cfg)
    assert np.isfinite(float(val)) and float(val) > 0 and "raw_mse" in aux
    gn = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g))))
    assert np.isfinite(gn) and gn > 0


def test_action_mask_excludes_padded_steps(head):
    apply_fn, params, cond = head
    x = jax.random.normal(jax.random.PRNGKey(1), (B, H, A))
    mask = jnp.array([[True, True, False, False]] * B)
    x2 = x.at[:, 2:].set(100.0)
    f = jax.jit(lambda xx: act_loss(apply_fn, params, xx, cond, None, action_mask=mask)[0])
    a, b = f(x), f(x2)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-6)


def test_samplers_shapes_determinism_and_step_counts(head):
    apply_fn, params, cond = head
    z0 = jax.random.normal(jax.random.PRNGKey(3), (B, H, A))
    calls = {"n": 0}

    def counting(p, z, r, t, c):
        calls["n"] += 1
        return apply_fn(p, z, r, t, c)

    fm_fn = jax.jit(lambda z: flow_matching_sample(apply_fn, params, cond, (B, H, A), z0=z, num_steps=10))
    fm = fm_fn(z0)
    assert fm.shape == (B, H, A)
    np.testing.assert_array_equal(fm, fm_fn(z0))
    dp = jax.jit(lambda z: diffusion_sample(counting, params, cond, (B, H, A), z0=z, num_steps=16))(z0)
    assert dp.shape == (B, H, A) and calls["n"] == 16 and np.isfinite(np.asarray(dp)).all()
    calls["n"] = 0
    ac = act_sample(counting, params, cond, (B, H, A), rng=jax.random.PRNGKey(0))
    assert calls["n"] == 1 and ac.shape == (B, H, A)
    with pytest.raises(ValueError):
        flow_matching_sample(apply_fn, params, cond, (B, H, A))
    with pytest.raises(ValueError):
        diffusion_sample(apply_fn, params, cond, (B, H, A), z0=z0, num_steps=200)


def test_euler_recovers_a_known_linear_flow():
    """For u(z,t) = z - x* (the exact velocity of z_t = (1-t)x* + t eps), Euler lands on x* exactly."""
    x_star = jnp.full((1, H, A), 0.7)
    z0 = jax.random.normal(jax.random.PRNGKey(0), (1, H, A))
    # velocity v = eps - x*; along the path eps = (z - (1-t) x*)/t, so v = (z - x*)/t
    apply_fn = lambda p, z, r, t, c: (z - x_star) / t[:, None, None]  # noqa: E731
    out = flow_matching_sample(apply_fn, None, None, (1, H, A), z0=z0, num_steps=10)
    np.testing.assert_allclose(out, x_star, atol=1e-5)


def test_cosine_schedule_and_ddim_with_oracle_noise():
    abar = alphas_cumprod(100)
    assert abar.shape == (100,) and np.all(np.diff(abar) < 0) and 0 < abar[-1] < abar[0] < 1
    x_star = jnp.full((2, H, A), -0.3)
    z0 = jax.random.normal(jax.random.PRNGKey(0), (2, H, A))
    ab = jnp.asarray(abar, jnp.float32)

    def oracle(p, z, r, t, c):  # the exact epsilon for a point-mass data distribution
        a = ab[jnp.round(t * 100).astype(jnp.int32)][:, None, None]
        return (z - jnp.sqrt(a) * x_star) / jnp.sqrt(1 - a)

    out = diffusion_sample(oracle, None, None, (2, H, A), z0=z0, num_steps=16)
    np.testing.assert_allclose(out, x_star, atol=1e-3)
