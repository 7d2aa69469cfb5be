"""Tests of the assembled policy (dem_jax/policy.py): one jitted act call on the one model, errors, normalisers."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _tiny import tiny_config
from dem_jax.model import DEMModel
from dem_jax.normalization import Normalizer, fit_chain
from dem_jax.policy import InferenceOptions, Policy


def _open_head(params, seed=3):
    """Randomise the zero-initialised head tensors so every branch (and the vision tower) matters."""
    flat = jax.tree_util.tree_flatten_with_path(params["head"])[0]
    keys = iter(jax.random.split(jax.random.key(seed), len(flat)))
    head = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(next(keys), x.shape) if not np.any(np.asarray(x))
                        else x, params["head"])
    return {**params, "head": head}


@pytest.fixture(scope="module")
def pol():
    return Policy.create(tiny_config(language="minilm"), jax.random.key(0))


def _obs(b=2, seed=0, size=40):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (b, 2, size, size, 3), dtype=np.uint8),
            rng.normal(size=(b, 5)).astype(np.float32))


def test_act_shapes_and_no_recompile(pol):
    imgs, st = _obs()
    a = pol.act(imgs, st, "open the left drawer", rng=jax.random.key(1))
    assert a.shape == (2, 4, 3) and a.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(a)))
    n = pol.trace_count
    a2 = pol.act(imgs + 1, st * 2, "open the left drawer", rng=jax.random.key(2))
    a3 = pol.act(imgs, st, ["close the door", "pick the cup"], rng=jax.random.key(3))
    assert pol.trace_count == n and pol._act_jit._cache_size() == n
    assert float(jnp.abs(a2 - a).max()) > 0 and a3.shape == (2, 4, 3)
    tok, mask = pol.language.encode(["close the door"])
    a4 = pol.act(imgs, st, (tok, mask), rng=jax.random.key(3))  # cached tokens, broadcast over B
    assert pol.trace_count == n and a4.shape == (2, 4, 3)


def test_act_is_the_models_sample_actions(pol):
    """act == DEMModel.sample_actions of the same params (fp32, no packing, generic head) for the same z0."""
    imgs, st = _obs(seed=9)
    params = _open_head(pol.params)
    plain = Policy(pol.config, params, pol.normalizers, InferenceOptions(dtype="float32", fast_head=False,
                                                                         packed_weights=False), language=pol.language)
    fast = Policy(pol.config, params, pol.normalizers, InferenceOptions(dtype="float32"), language=pol.language)
    z0 = jax.random.normal(jax.random.key(4), (2, 4, 3))
    lang = pol.model.encode_instructions(["open the left drawer"] * 2)
    want = pol.model.sample_actions(params, pol.normalizers, imgs, st, lang, z0=z0)
    np.testing.assert_allclose(np.asarray(plain.act(imgs, st, "open the left drawer", z0=z0)), np.asarray(want),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fast.act(imgs, st, "open the left drawer", z0=z0)), np.asarray(want),
                               rtol=1e-5, atol=1e-5)
    assert float(np.abs(np.asarray(want) - np.asarray(z0)).max()) > 0.01  # the head does real work


def test_act_function_is_the_pure_program_behind_act(pol):
    """act_function(**act_inputs(...)) returns act's actions; it lowers to one program; act_inputs checks inputs."""
    imgs, st = _obs(seed=7)
    ref = np.asarray(pol.act(imgs, st, "open the left drawer", rng=jax.random.key(4)))
    n = pol.trace_count
    inputs = pol.act_inputs(imgs, st, "open the left drawer", rng=jax.random.key(4))
    np.testing.assert_array_equal(np.asarray(pol.act_function(**inputs)), ref)
    assert pol.trace_count == n  # the same compiled program as act
    assert "ENTRY" in pol.act_function.lower(**inputs).compile().as_text()
    other = np.asarray(pol.act_function(**{**inputs, "key": jax.random.key(5)}))
    assert float(np.abs(other - ref).max()) > 0
    with pytest.raises(ValueError, match="exactly one of rng or z0"):
        pol.act_inputs(imgs, st, "open", rng=None)


def test_inputs_on_host_or_device_in_any_dtype_give_the_same_call(pol):
    """act takes numpy / jax arrays of other dtypes for state, z0 and cached tokens: same actions, no retrace."""
    imgs, st = _obs(seed=5)
    tok, mask = pol.language.encode(["close the door"])
    z0 = np.asarray(jax.random.normal(jax.random.key(6), (2, 4, 3)))
    ref = np.asarray(pol.act(imgs, st, (tok, mask), z0=z0))
    n = pol.trace_count
    alt = [(jnp.asarray(st), np.asarray(tok), np.asarray(mask).astype(np.int32), jnp.asarray(z0)),
           (st.astype(np.float64), jnp.asarray(tok), jnp.asarray(mask), z0.astype(np.float16).astype(np.float64))]
    for s_, t_, m_, z_ in alt:
        a = np.asarray(pol.act(imgs, s_, (t_, m_), z0=z_))
        np.testing.assert_allclose(a, ref, rtol=1e-6, atol=1e-3 if z_.dtype == np.float64 else 0)
    assert pol.trace_count == n
    with pytest.raises(ValueError, match="z0 must be"):
        pol.act(imgs, st, (tok, mask), z0=z0[:, :2])


def test_zero_head_gives_z0_times_std_plus_mean(pol):
    imgs, st = _obs()
    old = dict(pol.normalizers)
    try:
        pol.set_normalizers(action=Normalizer.from_mean_std([1.0, -2.0, 3.0], [0.5, 2.0, 4.0]))
        z0 = jax.random.normal(jax.random.key(4), (2, 4, 3))
        a = pol.act(imgs, st, "open the left drawer", z0=z0)
        np.testing.assert_allclose(np.asarray(a), np.asarray(z0) * [0.5, 2.0, 4.0] + [1.0, -2.0, 3.0], rtol=1e-6)
    finally:
        pol.normalizers = old


def test_inference_params_cast_once_and_follow_replacement():
    pol = Policy.create(tiny_config(), jax.random.key(5), options=InferenceOptions(dtype="bfloat16"))
    ip = pol.inference_params()
    assert {x.dtype for x in jax.tree.leaves({k: ip[k] for k in ("vision", "head")})} == {jnp.dtype(jnp.bfloat16)}
    assert pol.inference_params() is ip  # cached: no per-call casts
    imgs, st = _obs()
    z0 = jax.random.normal(jax.random.key(6), (2, 4, 3))
    a = pol.act(imgs, st, "x", z0=z0)
    pol.params = _open_head(pol.params)  # a new tree -> a new cast, same compiled function
    b = pol.act(imgs, st, "x", z0=z0)
    assert pol.inference_params() is not ip and float(jnp.abs(b - a).max()) > 0
    pol.params["head"] = jax.tree.map(jnp.zeros_like, pol.params["head"])  # top-level replacement
    np.testing.assert_array_equal(np.asarray(pol.act(imgs, st, "x", z0=z0)), np.asarray(a))
    assert pol.trace_count == 1


def test_bad_inputs_raise_clear_errors(pol):
    imgs, st = _obs()
    k = jax.random.key(0)
    with pytest.raises(ValueError, match="uint8"):
        pol.act(imgs.astype(np.float32), st, "x", rng=k)
    with pytest.raises(ValueError, match=r"\[B, K, H, W, 3\]"):
        pol.act(imgs[:, 0], st, "x", rng=k)
    with pytest.raises(ValueError, match="cameras"):
        pol.act(imgs[:, :1], st, "x", rng=k)
    with pytest.raises(ValueError, match="state must be"):
        pol.act(imgs, st[:, :4], "x", rng=k)
    with pytest.raises(ValueError, match="non-finite"):
        pol.act(imgs, np.where(np.arange(5) == 2, np.nan, st), "x", rng=k)
    with pytest.raises(ValueError, match="exactly one"):
        pol.act(imgs, st, "x")
    with pytest.raises(ValueError, match="instructions for a batch"):
        pol.act(imgs, st, ["a", "b", "c"], rng=k)
    with pytest.raises(ValueError, match="tokens incl"):
        pol.act(imgs, st, " ".join(["drawer"] * 40), rng=k)
    with pytest.raises(ValueError, match="cached instruction"):
        pol.act(imgs, st, (jnp.zeros((2, 32, 7)), jnp.ones((2, 32), bool)), rng=k)
    long = "open the drawer " * 700
    with pytest.raises(ValueError) as e:
        pol.act(imgs, st, long, rng=k)
    assert len(str(e.value)) < 200  # the message quotes the start of a long instruction, not all of it


def test_per_step_language_matches_cached(pol):
    imgs, st = _obs(b=1)
    z0 = jax.random.normal(jax.random.key(5), (1, 4, 3))
    params = _open_head(pol.params)
    step = Policy(pol.config, params, None, InferenceOptions(dtype="float32", language_per_step=True),
                  language=pol.language)
    cached = Policy(pol.config, params, None, InferenceOptions(dtype="float32"), language=pol.language)
    a_step = step.act(imgs, st, "open the left drawer", z0=z0)
    a_cached = cached.act(imgs, st, "open the left drawer", z0=z0)
    a_other = cached.act(imgs, st, "close the microwave", z0=z0)
    np.testing.assert_allclose(np.asarray(a_step), np.asarray(a_cached), rtol=1e-4, atol=1e-5)
    assert float(jnp.abs(a_other - a_cached).max()) > 1e-5


def test_model_loss_gradients_and_freeze():
    """DEMModel.compute_loss: finite loss, gradients into vision and head; a frozen tower gets none."""
    model = DEMModel.from_config(tiny_config(language="minilm"))
    params = _open_head(model.init(jax.random.key(0)))
    imgs, st = _obs(b=3, size=32)
    from dem_jax.model import normalizers
    norms = normalizers({"state": {"mean": np.zeros(5), "std": np.ones(5)},
                         "action": {"mean": np.zeros(3), "std": np.ones(3)}})
    consts = {"norms": norms, "lang": model.encode_instructions(["a", "b", "c"])}
    batch = {"images": imgs, "state": st, "actions": np.random.default_rng(0).normal(size=(3, 4, 3)),
             "task_index": np.arange(3)}
    (loss, aux), g = jax.jit(jax.value_and_grad(lambda p: model.compute_loss(p, consts, batch, jax.random.key(0)),
                                                has_aux=True))(params)
    assert np.isfinite(float(loss)) and {"raw_mse", "loss_mf", "disp"} <= set(aux)
    gv = sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(g["vision"]))
    gh = sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(g["head"]))
    assert gv > 0 and gh > 0 and np.isfinite(gv) and np.isfinite(gh)
    assert set(jax.tree.leaves(model.param_labels(params))) == {"vision", "head"}
    frozen_model = DEMModel.from_config(tiny_config(language="minilm", freeze_vision=True), language=model.language)
    frozen = jax.tree.map(lambda lab: lab == "frozen", frozen_model.param_labels(params))
    g2 = jax.jit(jax.grad(lambda p: frozen_model.compute_loss(p, consts, batch, jax.random.key(0), frozen)[0]))(params)
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(g2["vision"]))
    assert set(jax.tree.leaves(frozen_model.param_labels(params))) == {"frozen", "head"}


def test_trainable_language_gets_params_and_gradients():
    from dem_jax.language import BertConfig, make_language_encoder
    enc = make_language_encoder("bert", random_init=True, config=BertConfig(
        hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32, add_pooler=False))
    model = DEMModel.from_config(tiny_config(language="bert", freeze_language=False), language=enc)
    params = _open_head(model.init(jax.random.key(1)))
    assert model.language_in_step and "language" in params and "language" in jax.tree.leaves(model.param_labels(params))
    lang = model.encode_instructions(["open the drawer", "close it"])
    assert set(lang) == {"ids", "mask"} and lang["ids"].shape == (2, 32)
    imgs, st = _obs(b=2, size=32)
    from dem_jax.model import normalizers
    norms = normalizers({"state": {"mean": np.zeros(5), "std": np.ones(5)},
                         "action": {"mean": np.zeros(3), "std": np.ones(3)}})
    batch = {"images": imgs, "state": st, "actions": np.zeros((2, 4, 3), np.float32), "task_index": np.arange(2)}
    g = jax.jit(jax.grad(lambda q: model.compute_loss(q, {"norms": norms, "lang": lang}, batch,
                                                      jax.random.key(0))[0]))(params)
    assert sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(g["language"])) > 0


def test_cached_kind_and_normaliser_set():
    with pytest.raises(ValueError, match="language_dim"):
        Policy.create(tiny_config(language="cached"), jax.random.key(0))
    p = Policy(tiny_config(language="cached", language_dim=6), {})
    rng = np.random.default_rng(0)
    acts, states = rng.normal(2, 3, (100, 4, 3)), rng.normal(size=(100, 5))
    p.set_normalizers(action=fit_chain(acts), state=fit_chain(states))
    np.testing.assert_allclose(np.asarray(p.normalizers["action"].scale),
                               acts.reshape(-1, 3).std(0, ddof=1), rtol=1e-5)
    with pytest.raises(ValueError, match="dim 3"):
        p.set_normalizers(action=Normalizer.identity(4))
    with pytest.raises(ValueError, match="no language encoder"):
        p.language_inputs("open", 1)


def test_non_finite_statistics_are_refused():
    from dem_jax.model import normalizers
    with pytest.raises(ValueError, match="not finite"):
        normalizers({"state": {"mean": [np.nan], "std": [1.0]}, "action": {"mean": [0.0], "std": [1.0]}})
    with pytest.raises(ValueError, match="lack 'action'"):
        normalizers({"state": {"mean": [0.0], "std": [1.0]}})


@pytest.mark.slow
def test_full_size_act_random_weights():
    """ConvNeXt-B stage 3 + new100m head, 768-d cached language tokens: act -> finite [1, 16, 12]."""
    from dem_jax import config as config_lib
    cfg = config_lib.to_dict(config_lib.base_config())
    cfg["model"].update(language="cached", language_dim=768)
    pol = Policy.create(cfg, jax.random.key(0))
    n_vis = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(pol.params["vision"]))
    n_head = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(pol.params["head"]))
    assert (n_vis, n_head) == (87_566_464, 107_325_708)
    pol.params = _open_head(pol.params)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (1, 2, 256, 256, 3), dtype=np.uint8)
    st = rng.normal(size=(1, 16)).astype(np.float32)
    lang = (jnp.asarray(rng.normal(size=(1, 32, 768)), jnp.float32), jnp.arange(32)[None] < 6)
    a = pol.act(imgs, st, lang, rng=jax.random.key(1))
    assert a.shape == (1, 16, 12) and np.all(np.isfinite(np.asarray(a)))
    n = pol.trace_count
    a2 = pol.act(imgs, st, lang, rng=jax.random.key(2))
    assert pol.trace_count == n == 1 and pol._act_jit._cache_size() == 1
    assert float(jnp.abs(a2 - a).max()) > 0


@pytest.mark.parametrize("nfe", [1, 3])
def test_fast_head_matches_generic_path(nfe):
    """Precomputed AdaLN modulations + one K|V matmul give the generic head's actions (fp32)."""
    cfg = tiny_config()
    fast = Policy.create(cfg, jax.random.key(7), options=InferenceOptions(dtype="float32", nfe=nfe))
    fast.params = _open_head(fast.params)
    slow = Policy(cfg, fast.params, fast.normalizers, InferenceOptions(dtype="float32", nfe=nfe, fast_head=False),
                  language=fast.language)
    assert "head_fast" in fast.inference_params() and "head_fast" not in slow.inference_params()
    assert fast.inference_params()["head_fast"]["mods"].shape == (nfe, 2, 1, 6 * 32)
    imgs, st = _obs()
    z0 = jax.random.normal(jax.random.key(8), (2, 4, 3))
    a, b = np.asarray(fast.act(imgs, st, "x", z0=z0)), np.asarray(slow.act(imgs, st, "x", z0=z0))
    assert np.abs(b - np.asarray(z0)).max() > 0.1  # the head does real work
    np.testing.assert_allclose(a, b, atol=2e-5, rtol=1e-5)
    fast.params = {**fast.params, "head": jax.tree.map(lambda x: 1.1 * x, fast.params["head"])}  # recomputed
    slow.params = fast.params
    np.testing.assert_allclose(np.asarray(fast.act(imgs, st, "x", z0=z0)), np.asarray(slow.act(imgs, st, "x", z0=z0)),
                               atol=2e-5, rtol=1e-5)
