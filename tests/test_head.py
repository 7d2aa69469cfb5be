"""Tests of the DEM token-transformer head (dem_jax/heads/transformer.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax.heads import head_apply_fn
from dem_jax.heads.transformer import init_head, make_head
from dem_jax.heads.transformer import TokenTransformer, timestep_embedding

TINY = dict(vis_dim=8, lang_dim=6, proprio_dim=5, action_dim=3, chunk=4, dim=32, depth=3, heads=4)


def _count(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def _inputs(b=2, nv=6, nl=4, seed=0):
    ks = jax.random.split(jax.random.key(seed), 6)
    return dict(z=jax.random.normal(ks[0], (b, 4, 3)), r=jax.random.uniform(ks[1], (b,)) * 0.5,
                t=0.5 + jax.random.uniform(ks[2], (b,)) * 0.5,
                vis=jax.random.normal(ks[3], (b, nv, 8)), lang=jax.random.normal(ks[4], (b, nl, 6)),
                prop=jax.random.normal(ks[5], (b, 5)))


def _open_gates(params, seed=1):
    """Randomise every zero-initialised tensor (ada, gate, out) so all branches are active."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    keys = iter(jax.random.split(jax.random.key(seed), len(flat)))
    def f(path, x):
        k = next(keys)
        return x + 0.1 * jax.random.normal(k, x.shape) if not np.any(np.asarray(x)) else x
    return jax.tree_util.tree_map_with_path(f, params)


@pytest.mark.parametrize("lang_dim,expected", [(768, 107_325_708), (384, 107_030_796)])
def test_new100m_param_count(lang_dim, expected):
    head = make_head("new100m", vis_dim=512, lang_dim=lang_dim)
    shapes = jax.eval_shape(lambda k: init_head(head, k), jax.random.key(0))
    assert _count(shapes) == expected
    assert len(jax.tree.leaves(shapes)) == 156
    blk = shapes["params"]["blocks"]["0"]
    assert _count(blk) == 12_991_488
    assert blk["ada_block"]["ada"]["1"]["kernel"].shape == (768, 6 * 768)


def test_presets_and_bad_size():
    assert (make_head("small").dim, make_head("small").heads) == (384, 8)
    assert (make_head("large").dim, make_head("large").depth) == (1024, 12)
    with pytest.raises(ValueError, match="unknown head size"):
        make_head("huge")


def test_zero_at_init_and_shapes():
    head = TokenTransformer(**TINY)
    x = _inputs()
    params = init_head(head, jax.random.key(0))
    u, mid = head.apply(params, x["z"], x["r"], x["t"], x["vis"], x["lang"], None, x["prop"],
                        return_hidden=True, method=TokenTransformer.forward)
    assert u.shape == (2, 4, 3) and u.dtype == jnp.float32
    assert mid.shape == (2, 4, 32)
    assert np.all(np.asarray(u) == 0.0)


def test_ctx_layout_and_545_tokens():
    head = TokenTransformer(**TINY)
    x = _inputs()
    params = init_head(head, jax.random.key(0))
    lang_mask = jnp.array([[True, True, False, False], [True, True, True, True]])
    ctx, mask = head.apply(params, x["vis"], x["lang"], lang_mask, x["prop"], method=TokenTransformer.build_ctx)
    assert ctx.shape == (2, 6 + 4 + 1, 32)
    np.testing.assert_array_equal(np.asarray(mask[:, 6:10]), np.asarray(lang_mask))
    assert np.all(np.asarray(mask[:, :6])) and np.all(np.asarray(mask[:, -1]))
    p = params["params"]
    want_prop = x["prop"] @ p["prop_proj"]["kernel"] + p["prop_proj"]["bias"] + p["modality"][2]
    np.testing.assert_allclose(np.asarray(ctx[:, -1]), np.asarray(want_prop), rtol=1e-5, atol=1e-6)
    # full size: 2 cameras x 256 ConvNeXt stage-3 tokens + 32 language + 1 proprio
    big = make_head("new100m", vis_dim=512, lang_dim=768)
    pshape = jax.eval_shape(lambda k: init_head(big, k), jax.random.key(0))
    out = jax.eval_shape(lambda p: big.apply(p, jnp.zeros((1, 512, 512)), jnp.zeros((1, 32, 768)),
                                             jnp.ones((1, 32), bool), jnp.zeros((1, 16)),
                                             method=TokenTransformer.build_ctx), pshape)
    assert out[0].shape == (1, 545, 768) and out[1].shape == (1, 545)


def test_masked_language_tokens_do_not_change_u():
    head = TokenTransformer(**TINY)
    x = _inputs()
    params = _open_gates(init_head(head, jax.random.key(0)))
    lang_mask = jnp.array([[True, True, False, False]] * 2)

    def u_of(lang):
        return head.apply(params, x["z"], x["r"], x["t"], x["vis"], lang, lang_mask, x["prop"],
                          method=TokenTransformer.forward)

    u0 = u_of(x["lang"])
    assert float(jnp.abs(u0).max()) > 1e-3
    masked = x["lang"].at[:, 2:].set(100.0 * jax.random.normal(jax.random.key(5), (2, 2, 6)))
    np.testing.assert_allclose(np.asarray(u_of(masked)), np.asarray(u0), atol=1e-6)
    valid = x["lang"].at[:, 0].add(1.0)
    assert float(jnp.abs(u_of(valid) - u0).max()) > 1e-4


def test_prebuilt_ctx_equals_forward_and_apply_fn():
    head = TokenTransformer(**TINY)
    x = _inputs()
    params = _open_gates(init_head(head, jax.random.key(0)))
    u = head.apply(params, x["z"], x["r"], x["t"], x["vis"], x["lang"], None, x["prop"],
                   method=TokenTransformer.forward)
    cond = head.apply(params, x["vis"], x["lang"], None, x["prop"], method=TokenTransformer.build_ctx)
    u2 = head_apply_fn(head)(params, x["z"], x["r"], x["t"], cond)
    np.testing.assert_array_equal(np.asarray(u), np.asarray(u2))
    # r and t enter through separate embeddings: swapping them changes u
    u3 = head_apply_fn(head)(params, x["z"], x["t"], x["r"], cond)
    assert float(jnp.abs(u3 - u).max()) > 1e-5


def test_bf16_compute_close_to_fp32():
    x = _inputs()
    h32, h16 = TokenTransformer(**TINY), TokenTransformer(**TINY, dtype=jnp.bfloat16)
    params = _open_gates(init_head(h32, jax.random.key(0)))
    args = (x["z"], x["r"], x["t"], x["vis"], x["lang"], None, x["prop"])
    u32 = h32.apply(params, *args, method=TokenTransformer.forward)
    u16 = h16.apply(params, *args, method=TokenTransformer.forward)
    assert u16.dtype == jnp.float32
    err = float(jnp.abs(u16 - u32).max() / jnp.abs(u32).max())
    assert err < 0.05


def test_timestep_embedding_sin_then_cos():
    t = jnp.array([0.0, 0.3])
    e = np.asarray(timestep_embedding(t, 8))
    f = np.exp(-np.log(10000.0) * np.arange(4) / 4)
    np.testing.assert_allclose(e[1], np.concatenate([np.sin(0.3 * f), np.cos(0.3 * f)]), rtol=1e-6)
    np.testing.assert_array_equal(e[0], [0, 0, 0, 0, 1, 1, 1, 1])


def test_init_matches_torch_default_bounds():
    head = TokenTransformer(vis_dim=512, lang_dim=384, dim=256, depth=2, heads=4)
    p = init_head(head, jax.random.key(0))["params"]
    w = np.asarray(p["vis_proj"]["kernel"])
    b = np.asarray(p["vis_proj"]["bias"])
    bound = 1 / np.sqrt(512)
    assert np.abs(w).max() <= bound and np.abs(w).max() > 0.9 * bound
    assert np.abs(b).max() <= bound and np.abs(b).max() > 0.5 * bound
    assert abs(np.asarray(p["modality"]).std() - 0.02) < 0.002
    for blk in p["blocks"].values():
        assert not np.any(np.asarray(blk["gate"]))
        assert not np.any(np.asarray(blk["ada_block"]["ada"]["1"]["kernel"]))
    assert not np.any(np.asarray(p["out"]["kernel"]))
