"""The Pallas ConvNeXt depthwise kernel (run in Pallas' interpreter on CPU) against the XLA path."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax.bench.latency import parse_variant
from _tiny import tiny_config
from dem_jax.policy import InferenceOptions, Policy
from dem_jax.vision import build_vision
from dem_jax.inference import convnext_pallas as kp


@pytest.mark.parametrize("depthwise,downsample", [("pallas", "matmul"), ("taps", "matmul"), ("mixed", "conv")])
def test_convnext_impls_equal_grouped_conv(depthwise, downsample):
    """Same params, same outputs (float32) as the grouped-conv model, at two sizes and batch 3."""
    conv = build_vision("convnext_test", 64)
    other = build_vision("convnext_test", 64, depthwise=depthwise, downsample=downsample)
    params = conv.init(jax.random.PRNGKey(1))
    assert jax.tree.structure(params) == jax.tree.structure(other.init(jax.random.PRNGKey(1)))
    rng = np.random.default_rng(5)
    params = jax.tree.map(lambda p: np.asarray(p) + 0.3 * rng.normal(size=p.shape).astype(np.float32), params)
    x = jnp.asarray(rng.uniform(size=(3, 64, 64, 3)), jnp.float32)
    a = np.asarray(jax.jit(conv.module.apply)({"params": params}, x))
    b = np.asarray(jax.jit(other.module.apply)({"params": params}, x))
    assert np.abs(a).max() > 1.0
    np.testing.assert_allclose(b, a, atol=2e-5 * np.abs(a).max())


def test_dwconv_kernel_tiles_and_rejects_bad_shapes():
    assert kp.channel_tile(64, 128) == 32 and kp.channel_tile(16, 512) == 128 and kp.channel_tile(256, 16) == 16
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 5, 16, 256)), jnp.float32)  # odd height, 2 channel tiles
    k = jnp.asarray(rng.normal(size=(7, 7, 1, 256)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(256,)), jnp.float32)
    ref = jax.lax.conv_general_dilated(x, k, (1, 1), ((3, 3), (3, 3)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                       feature_group_count=256) + b
    np.testing.assert_allclose(kp.dwconv(x, k, b), ref, atol=1e-4)
    with pytest.raises(ValueError, match="power-of-two"):
        kp.dwconv(jnp.zeros((1, 8, 12, 16)), jnp.zeros((7, 7, 1, 16)), jnp.zeros(16))
    with pytest.raises(ValueError, match="kernel"):
        kp.dwconv(jnp.zeros((1, 8, 16, 16)), jnp.zeros((3, 3, 1, 16)), jnp.zeros(16))


def _pallas_policy():
    opts = InferenceOptions(dtype="float32", vision_depthwise="pallas", vision_downsample="matmul")
    return Policy.create(tiny_config(language="cached", language_dim=8), jax.random.key(0), options=opts)


def test_pallas_policy_trains_with_the_xla_path():
    """The Pallas kernels are inference only: the model that trains keeps the XLA convolutions, same params."""
    pol = _pallas_policy()
    assert pol.infer_model.vision.module.depthwise == "pallas" and pol.model.vision.module.depthwise != "pallas"
    assert pol.infer_model.vision.module.downsample == "matmul"
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 32, 32, 3)), jnp.float32)
    grads = jax.jit(jax.grad(lambda p: pol.model.vision.module.apply({"params": p}, x).sum()))(pol.params["vision"])
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


@pytest.mark.slow
def test_pallas_policy_acts_like_the_conv_policy():
    pol = _pallas_policy()
    r = np.random.default_rng(7)  # a random head: the zero-initialised one ignores the vision tokens
    pol.params["head"] = jax.tree.map(lambda x: np.asarray(x) + 0.2 * r.normal(size=x.shape).astype(np.float32),
                                      pol.params["head"])
    ref = Policy(pol.config, pol.params, pol.normalizers,
                 pol.options.replace(vision_depthwise="conv", vision_downsample="conv"), language=pol.language)
    rng = np.random.default_rng(1)
    imgs, st = rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(2, 5)).astype(np.float32)
    lang = (np.ones((1, 3, pol.language.dim), np.float32), np.ones((1, 3), bool))
    z0 = jax.random.normal(jax.random.key(3), (2, 4, 3))
    np.testing.assert_allclose(pol.act(imgs, st, lang, z0=z0), ref.act(imgs, st, lang, z0=z0), atol=1e-4)


def test_parse_variant():
    assert parse_variant("taps") == dict(depthwise="taps", downsample="conv", packed=False, fast_head=True,
                                         fold=False)
    assert parse_variant("pallas+matmul+packed+generic") == dict(depthwise="pallas", downsample="matmul",
                                                                 packed=True, fast_head=False, fold=False)
    assert parse_variant("mixed+packedsmall+fold") == dict(depthwise="mixed", downsample="conv", packed=32768,
                                                           fast_head=True, fold=True)
    assert parse_variant("taps+packedsmall")["packed"] == 32768
    with pytest.raises(ValueError, match="unknown variant token"):
        parse_variant("taps+fast")
