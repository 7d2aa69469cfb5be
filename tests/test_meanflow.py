"""Tests of the MeanFlow objective and sampler (dem_jax/heads/meanflow.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from dem_jax.heads import head_apply_fn
from dem_jax.heads.meanflow import (MeanFlowConfig, dispersive_loss, meanflow_loss, meanflow_target, sample,
                                    sample_rt)
from dem_jax.heads.transformer import TokenTransformer, init_head

TINY = dict(vis_dim=8, lang_dim=6, proprio_dim=5, action_dim=3, chunk=4, dim=32, depth=2, heads=4)


def _setup(seed=0, b=4):
    head = TokenTransformer(**TINY)
    params = init_head(head, jax.random.key(seed))
    # open the zero-initialised branches so u depends on (z, r, t)
    params = jax.tree.map(lambda x: x + 0.05 * jnp.sin(jnp.arange(x.size).reshape(x.shape) + 1.0)
                          if not np.any(np.asarray(x)) else x, params)
    ks = jax.random.split(jax.random.key(seed + 100), 4)
    cond = head.apply(params, jax.random.normal(ks[0], (b, 5, 8)), jax.random.normal(ks[1], (b, 3, 6)),
                      None, jax.random.normal(ks[2], (b, 5)), method=TokenTransformer.build_ctx)
    x = jax.random.normal(ks[3], (b, 4, 3))
    return head, head_apply_fn(head), params, cond, x


def test_sample_rt_distribution():
    r, t = sample_rt(jax.random.key(0), 20000, MeanFlowConfig())
    r, t = np.asarray(r), np.asarray(t)
    assert np.all(r <= t) and np.all((t > 0) & (t < 1))
    assert abs(np.mean(r == t) - 0.5) < 0.02
    # max of two logit-normal(-0.4, 1) draws: median of t is sigmoid(-0.4 + 1 * z_{sqrt(.5)})
    assert abs(np.median(t) - 1 / (1 + np.exp(-(-0.4 + 0.5449)))) < 0.01


def test_target_equals_v_when_r_equals_t():
    _, f, params, cond, x = _setup()
    b = x.shape[0]
    eps = jax.random.normal(jax.random.key(3), x.shape)
    t = jnp.linspace(0.2, 0.9, b)
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    v = eps - x
    u, dudt = jax.jit(lambda *a: jax.jvp(lambda z_, r_, t_: f(params, z_, r_, t_, cond), a,
                                         (v, jnp.zeros(b), jnp.ones(b))))(z, t, t)
    assert float(jnp.abs(dudt).max()) > 1e-4
    np.testing.assert_array_equal(np.asarray(meanflow_target(v, t, t, dudt)), np.asarray(v))
    r = t - 0.1
    np.testing.assert_allclose(np.asarray(meanflow_target(v, r, t, dudt)),
                               np.asarray(v - 0.1 * dudt), rtol=1e-6, atol=1e-7)


def test_jvp_tangent_is_total_derivative():
    """du/dt along (v, 0, 1) equals a central finite difference of u(z + s v, r, t + s)."""
    _, f, params, cond, x = _setup()
    b = x.shape[0]
    v = jax.random.normal(jax.random.key(4), x.shape)
    r, t = jnp.full((b,), 0.2), jnp.full((b,), 0.7)
    _, dudt = jax.jvp(lambda z_, r_, t_: f(params, z_, r_, t_, cond), (x, r, t), (v, jnp.zeros(b), jnp.ones(b)))
    h = 1e-3
    fd = (f(params, x + h * v, r, t + h, cond) - f(params, x - h * v, r, t - h, cond)) / (2 * h)
    np.testing.assert_allclose(np.asarray(dudt), np.asarray(fd), rtol=1e-2, atol=1e-4)


def test_loss_matches_manual_formula():
    _, f, params, cond, x = _setup()
    cfg = MeanFlowConfig(dispersive_weight=0.0)
    rng = jax.random.key(7)
    loss, aux = meanflow_loss(f, params, x, cond, rng, cfg)
    k_eps, k_rt = jax.random.split(rng)
    eps = jax.random.normal(k_eps, x.shape)
    r, t = sample_rt(k_rt, x.shape[0], cfg)
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    v = eps - x
    u, dudt = jax.jvp(lambda a, b, c: f(params, a, b, c, cond), (z, r, t), (v, 0 * r, 0 * t + 1))
    sq = np.asarray(((u - (v - (t - r)[:, None, None] * dudt)) ** 2).mean(axis=(1, 2)))
    w = (sq + 1e-3) ** -0.5
    np.testing.assert_allclose(float(loss), np.mean(w * sq) / np.mean(w), rtol=1e-5)
    np.testing.assert_allclose(float(aux["raw_mse"]), sq.mean(), rtol=1e-5)
    assert "disp" not in aux


@pytest.mark.parametrize("weight", [0.0, 0.25])
def test_gradients_finite_and_nonzero(weight):
    _, f, params, cond, x = _setup()
    cfg = MeanFlowConfig(dispersive_weight=weight)
    (loss, aux), g = jax.jit(jax.value_and_grad(lambda p: meanflow_loss(f, p, x, cond, jax.random.key(1), cfg),
                                                has_aux=True))(params)
    leaves = jax.tree.leaves(g)
    assert np.isfinite(float(loss))
    assert all(np.all(np.isfinite(np.asarray(l))) for l in leaves)
    assert sum(float(jnp.abs(l).sum()) for l in leaves) > 0
    assert ("disp" in aux) == (weight > 0)
    # the gradient also reaches the context (i.e. the vision tower in the policy)
    gc = jax.jit(jax.grad(lambda c: meanflow_loss(f, params, x, (c, cond[1]), jax.random.key(1), cfg)[0]))(cond[0])
    assert np.all(np.isfinite(np.asarray(gc))) and float(jnp.abs(gc).max()) > 0


def test_dispersive_nan_free_with_duplicates_and_value():
    mid = jnp.stack([jnp.ones((4, 6)), jnp.ones((4, 6)), -jnp.ones((4, 6))])  # two identical samples
    g = jax.grad(lambda m: dispersive_loss(m, 0.5))(mid)
    assert np.all(np.isfinite(np.asarray(g)))
    # features +-1/sqrt(6): pairwise D2 in {0, 4}; 5 zero pairs and 4 at distance 4
    want = np.log((5 + 4 * np.exp(-4 / 0.5)) / 9)
    np.testing.assert_allclose(float(dispersive_loss(mid, 0.5)), want, rtol=1e-6)


def test_action_mask_excludes_padded_steps():
    from dem_jax.heads.meanflow import _per_sample_mse
    err2 = jnp.array([[[1.0, 3.0], [5.0, 7.0], [1e6, 1e6]]])  # [1, H=3, A=2]
    mask = jnp.array([[True, True, False]])
    np.testing.assert_allclose(np.asarray(_per_sample_mse(err2, mask)), [4.0])
    np.testing.assert_allclose(np.asarray(_per_sample_mse(err2[:, :2], None)), [4.0])
    _, f, params, cond, x = _setup()
    cfg = MeanFlowConfig(dispersive_weight=0.0)
    m = jnp.array([[1, 1, 0, 0]] * x.shape[0], bool)
    l1, _ = meanflow_loss(f, params, x, cond, jax.random.key(2), cfg, action_mask=m)
    l0, _ = meanflow_loss(f, params, x, cond, jax.random.key(2), cfg)
    assert np.isfinite(float(l1)) and float(l1) != pytest.approx(float(l0))


def test_sampler_shapes_determinism_and_one_step_formula():
    _, f, params, cond, _ = _setup()
    shape = (4, 4, 3)
    z0 = jax.random.normal(jax.random.key(9), shape)
    a1 = sample(f, params, cond, shape, z0=z0, nfe=1)
    want = z0 - f(params, z0, jnp.zeros(4), jnp.ones(4), cond)
    np.testing.assert_allclose(np.asarray(a1), np.asarray(want), rtol=1e-6, atol=1e-6)
    a4 = sample(f, params, cond, shape, z0=z0, nfe=4)
    assert a4.shape == shape and float(jnp.abs(a4 - a1).max()) > 1e-5
    np.testing.assert_array_equal(np.asarray(sample(f, params, cond, shape, z0=z0, nfe=4)), np.asarray(a4))
    r1 = sample(f, params, cond, shape, rng=jax.random.key(0))
    assert r1.shape == shape
    with pytest.raises(ValueError, match="nfe"):
        sample(f, params, cond, shape, z0=z0, nfe=0)
    with pytest.raises(ValueError, match="rng or z0"):
        sample(f, params, cond, shape)
    with pytest.raises(ValueError, match="z0 has shape"):
        sample(f, params, cond, shape, z0=z0[:2])


@pytest.mark.slow
def test_two_mode_target_one_step_samples_cover_both_modes():
    """A small head learns a bimodal chunk distribution (all entries +2 or -2) and one-step samples
    land in both modes, not in between."""
    cfg_head = dict(vis_dim=4, lang_dim=4, proprio_dim=2, action_dim=2, chunk=4, dim=64, depth=2, heads=4)
    head = TokenTransformer(**cfg_head)
    f = head_apply_fn(head)
    params = init_head(head, jax.random.key(0))
    b = 256
    cfg = MeanFlowConfig(dispersive_weight=0.25)
    opt = optax.adamw(1e-3, b1=0.9, b2=0.95, weight_decay=1e-4)
    state = opt.init(params)
    vis = jnp.ones((b, 1, 4)); lang = jnp.ones((b, 1, 4)); prop = jnp.zeros((b, 2))

    @jax.jit
    def step(params, state, rng):
        k_x, k_l = jax.random.split(rng)
        sign = jnp.where(jax.random.bernoulli(k_x, 0.5, (b, 1, 1)), 2.0, -2.0)
        x = jnp.broadcast_to(sign, (b, 4, 2))

        def loss_fn(p):
            cond = head.apply(p, vis, lang, None, prop, method=TokenTransformer.build_ctx)
            return meanflow_loss(f, p, x, cond, k_l, cfg)[0]

        loss, g = jax.value_and_grad(loss_fn)(params)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    rng = jax.random.key(1)
    for _ in range(1000):
        rng, k = jax.random.split(rng)
        params, state, loss = step(params, state, k)
    cond = head.apply(params, vis, lang, None, prop, method=TokenTransformer.build_ctx)
    a = np.asarray(sample(f, params, cond, (b, 4, 2), rng=jax.random.key(2))).mean(axis=(1, 2))
    pos, neg, mid = np.mean(a > 1.0), np.mean(a < -1.0), np.mean(np.abs(a) <= 1.0)
    print(f"two-mode: +2 {pos:.3f}, -2 {neg:.3f}, between {mid:.3f}, final loss {float(loss):.4f}")
    assert pos > 0.25 and neg > 0.25 and mid < 0.2


def test_dispersive_from_jvp_primal_equals_second_forward():
    """The reference runs a second plain forward for mid; taking mid from the JVP primal is the same
    function, so the loss difference and its gradient match that second pass."""
    _, f, params, cond, x = _setup()
    rng = jax.random.key(1)

    def parts(p, w):
        return meanflow_loss(f, p, x, cond, rng, MeanFlowConfig(dispersive_weight=w))[0]

    def second_forward(p):
        k_eps, k_rt = jax.random.split(rng)
        eps = jax.random.normal(k_eps, x.shape)
        r, t = sample_rt(k_rt, x.shape[0], MeanFlowConfig())
        z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
        return 0.25 * dispersive_loss(f(p, z, r, t, cond, return_hidden=True)[1], 0.5)

    np.testing.assert_allclose(float(parts(params, 0.25) - parts(params, 0.0)), float(second_forward(params)),
                               rtol=1e-5, atol=1e-7)
    g0, g1 = jax.grad(parts)(params, 0.0), jax.grad(parts)(params, 0.25)
    gd = jax.grad(second_forward)(params)
    for a, b, c in zip(jax.tree.leaves(g0), jax.tree.leaves(g1), jax.tree.leaves(gd)):
        np.testing.assert_allclose(np.asarray(b - a), np.asarray(c), atol=1e-6)
    assert sum(float(jnp.abs(c).sum()) for c in jax.tree.leaves(gd)) > 0
