"""dem_jax.inference.packing and InferenceOptions.packed_weights: one buffer per dtype, same tree, same actions."""
import jax
import jax.numpy as jnp
import numpy as np

from dem_jax.inference.packing import ALIGN, pack, unpack
from _tiny import tiny_config
from dem_jax.policy import InferenceOptions, Policy

F32 = InferenceOptions(dtype="float32")


def test_pack_roundtrip_inside_jit():
    rng = np.random.default_rng(0)
    tree = {"a": {"k": rng.normal(size=(3, 5)).astype(np.float32), "b": np.arange(7, dtype=np.int32)},
            "c": [jnp.asarray(rng.normal(size=(2, 2, 3)), jnp.bfloat16), jnp.float32(2.5) * jnp.ones(())]}
    bufs, layout = pack(tree)
    assert sorted(bufs) == ["bfloat16", "float32", "int32"] and all(b.ndim == 1 for b in bufs.values())
    assert all(off % ALIGN == 0 for _, off, _ in layout[1])
    back = jax.jit(lambda b: unpack(b, layout))(bufs)
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(back)):
        assert x.shape == y.shape and jnp.dtype(x.dtype) == y.dtype
        np.testing.assert_array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))
    assert pack(tree)[1] == layout and hash(layout) == hash(pack(tree)[1])


def test_packed_policy_same_actions_few_arguments():
    base = Policy.create(tiny_config(), jax.random.key(2), options=F32.replace(packed_weights=False))
    base.params["head"] = jax.tree.map(lambda x: x + 0.05, base.params["head"])
    packed = Policy(tiny_config(), base.params, base.normalizers, F32, language=base.language)
    rng = np.random.default_rng(1)
    imgs, st = rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(2, 5)).astype(np.float32)
    z0 = jax.random.normal(jax.random.key(3), (2, 4, 3))
    a, b = base.act(imgs, st, "x", z0=z0), packed.act(imgs, st, "x", z0=z0)
    # two programs: XLA may fuse them differently (one element 3e-8 apart on a 2026-12-24 CPU, equal on others)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    assert len(jax.tree.leaves(packed.call_params())) <= 3 < len(jax.tree.leaves(base.call_params()))
    assert packed.call_params() is packed.call_params()  # packed once, not per call
    packed.params = {**packed.params, "head": jax.tree.map(lambda x: 1.1 * x, packed.params["head"])}
    base.params = packed.params  # new weights: re-packed, same compiled program
    np.testing.assert_allclose(np.asarray(packed.act(imgs, st, "x", z0=z0)), np.asarray(base.act(imgs, st, "x", z0=z0)),
                               rtol=1e-6, atol=1e-6)
    assert packed.trace_count == 1


def test_packed_per_step_language_weights_travel_in_the_buffers():
    from dem_jax.language import BertConfig, make_language_encoder
    lang = make_language_encoder("bert", random_init=True, config=BertConfig(
        hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32, add_pooler=False))
    cfg = tiny_config(language="bert", language_checkpoint="random")
    step = F32.replace(language_per_step=True)
    base = Policy.create(cfg, jax.random.key(2), language=lang, options=step.replace(packed_weights=False))
    packed = Policy(cfg, base.params, base.normalizers, step, language=lang)
    rng = np.random.default_rng(1)
    imgs, st = rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8), rng.normal(size=(2, 5)).astype(np.float32)
    z0 = jax.random.normal(jax.random.key(3), (2, 4, 3))
    np.testing.assert_allclose(np.asarray(base.act(imgs, st, "open it", z0=z0)),
                               np.asarray(packed.act(imgs, st, "open it", z0=z0)), rtol=1e-6, atol=1e-6)
    assert set(packed.language_inputs("open it", 2)) == {"ids", "mask"}  # token ids; the weights are packed
    assert "language" in packed._packed[0] and len(jax.tree.leaves(packed.call_params())) <= 3


def test_pack_keeps_large_leaves_separate():
    rng = np.random.default_rng(0)
    tree = {"w": rng.normal(size=(64, 32)).astype(np.float32), "b": rng.normal(size=(32,)).astype(np.float32),
            "g": jnp.ones((5,), jnp.bfloat16)}
    bufs, layout = pack(tree, max_elems=100)
    assert sorted(bufs) == ["bfloat16", "float32", "separate"] and len(bufs["separate"]) == 1
    assert bufs["float32"].size == 32  # only the bias is packed
    back = jax.jit(lambda b: unpack(b, layout))(bufs)
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))
    pol = Policy.create(tiny_config(), jax.random.key(2), options=F32.replace(packed_max_elems=256))
    n_sep = len(pol.call_params()["packed"]["separate"])
    assert 0 < n_sep < len(jax.tree.leaves(pol.call_params())) < len(jax.tree.leaves(pol.inference_params()))
