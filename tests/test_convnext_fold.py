"""ConvNeXt blocks with LN affine and gamma folded into the matmuls (inference) against the plain network."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _tiny import tiny_config
from dem_jax.policy import InferenceOptions, Policy
from dem_jax.inference.convnext_fold import fold_convnext
from dem_jax.vision import build_vision


def _params(spec, seed=1):
    """Random params with every LN scale / bias and gamma far from their init (so a wrong fold shows)."""
    rng = np.random.default_rng(seed)
    p = spec.init(jax.random.PRNGKey(seed))
    return jax.tree.map(lambda a: np.asarray(a) + 0.3 * rng.normal(size=a.shape).astype(np.float32), p)


@pytest.mark.parametrize("depthwise", ["conv", "taps", "mixed"])
def test_folded_network_computes_the_same_tokens(depthwise):
    plain = build_vision("convnext_test", 64)
    folded = build_vision("convnext_test", 64, depthwise=depthwise, folded=True)
    params = _params(plain)
    fp = fold_convnext(params)
    assert jax.tree.structure(fp) == jax.tree.structure(folded.init(jax.random.PRNGKey(0)))
    assert "gamma" not in fp["stages_2"]["layers_0"] and "layer_norm" not in fp["stages_2"]["layers_0"]
    assert "scale" in fp["stages_1"]["downsample_norm"]  # only the blocks' norms fold
    x = jnp.asarray(np.random.default_rng(2).uniform(size=(3, 64, 64, 3)), jnp.float32)
    a = np.asarray(jax.jit(plain.module.apply)({"params": params}, x))
    b = np.asarray(jax.jit(folded.module.apply)({"params": fp}, x))
    assert np.abs(a).max() > 1.0
    np.testing.assert_allclose(b, a, atol=2e-5 * np.abs(a).max())
    # the folded params are not the plain ones applied to the folded module
    c = np.asarray(jax.jit(folded.module.apply)({"params": {**fp, "stages_0": params["stages_0"]}}, x))
    assert np.abs(c - a).max() > 1e-3 * np.abs(a).max()


def test_fold_rejects_folded_or_foreign_params():
    spec = build_vision("convnext_test", 32)
    fp = fold_convnext(_params(spec))
    with pytest.raises(ValueError, match="already folded"):
        fold_convnext(fp)
    with pytest.raises(ValueError, match="not ConvNeXt"):
        fold_convnext({"embeddings": {}})
    with pytest.raises(ValueError, match="ConvNeXt encoders only"):
        Policy(tiny_config(vision="vit_test"), {}, options=InferenceOptions(vision_fold=True))


def test_policy_vision_fold_acts_like_the_plain_policy_and_keeps_plain_params():
    opts = InferenceOptions(dtype="float32", vision_fold=True, packed_weights=False)
    pol = Policy.create(tiny_config(language="cached", language_dim=8), jax.random.key(0), options=opts)
    assert pol.infer_model.vision.module.folded and not pol.model.vision.module.folded
    assert "gamma" in pol.params["vision"]["stages_2"]["layers_0"]  # training / checkpoints see plain params
    pol.params["vision"] = _params(pol.model.vision, seed=4)
    rng = np.random.default_rng(7)  # a random head: the zero-initialised one ignores the vision tokens
    pol.params["head"] = jax.tree.map(lambda x: np.asarray(x) + 0.2 * rng.normal(size=x.shape).astype(np.float32),
                                      pol.params["head"])
    ref = Policy(pol.config, pol.params, pol.normalizers, opts.replace(vision_fold=False), language=pol.language)
    assert "gamma" not in pol.inference_params()["vision"]["stages_2"]["layers_0"]
    rng = np.random.default_rng(1)
    imgs, st = rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(2, 5)).astype(np.float32)
    lang = (np.ones((1, 3, pol.language.dim), np.float32), np.ones((1, 3), bool))
    z0 = jax.random.normal(jax.random.key(3), (2, 4, 3))
    a, b = np.asarray(pol.act(imgs, st, lang, z0=z0)), np.asarray(ref.act(imgs, st, lang, z0=z0))
    np.testing.assert_allclose(a, b, atol=1e-4 * max(1.0, np.abs(b).max()))


def test_from_policy_prepares_the_folded_inference_weights():
    """The rollout's PolicyFn of a vision_fold policy gives Policy.act's actions (the folded module would
    otherwise get the plain params)."""
    from types import SimpleNamespace

    from dem_jax.evaluation import from_policy
    opts = InferenceOptions(dtype="float32", vision_fold=True, packed_weights=False)
    pol = Policy.create(tiny_config(), jax.random.key(0), options=opts)
    pol.params["vision"] = _params(pol.model.vision, seed=4)
    rng = np.random.default_rng(7)
    pol.params["head"] = jax.tree.map(lambda x: np.asarray(x) + 0.2 * rng.normal(size=x.shape).astype(np.float32),
                                      pol.params["head"])
    fn = from_policy(pol, replan=2)
    prepared, norms = fn.program_params()
    assert "gamma" not in prepared["vision"]["stages_2"]["layers_0"] and "head_fast" in prepared
    assert "gamma" in fn.params[0]["vision"]["stages_2"]["layers_0"]  # the plain params are left as they are
    imgs, st = rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(2, 5)).astype(np.float32)
    obs = {"images": jnp.asarray(imgs), "state": jnp.asarray(st)}
    lang = fn.encode(["open the drawer"] * 2)
    key = jax.random.key(5)
    act = jax.jit(lambda p, o, la, k: fn.act(p, SimpleNamespace(obs=o), la, k))
    a = np.asarray(act((prepared, norms), obs, lang, key))
    b = np.asarray(pol.act(imgs, st, "open the drawer", rng=key))
    assert np.abs(b).max() > 0.1
    np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, np.abs(b).max()))
