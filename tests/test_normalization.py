"""Tests of the action / proprio normalisers (dem_jax/normalization.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dem_jax.normalization import ChainedNormalizer, Normalizer, chain, fit_chain, from_state_dict


def test_identity():
    n = Normalizer.identity(3)
    x = np.array([[1.0, -2.0, 3.0]], np.float32)
    np.testing.assert_array_equal(np.asarray(n.normalize(x)), x)
    np.testing.assert_array_equal(np.asarray(n.unnormalize(x)), x)


def test_fit_mean_std_ddof1_floor_and_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (50, 7, 3)).astype(np.float32)
    x[..., 2] = 5.0  # constant dim -> std floored at 1e-4
    n = Normalizer.fit_mean_std(x)
    flat = x.reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose(np.asarray(n.offset), flat.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(n.scale)[:2], flat.std(0, ddof=1)[:2], rtol=1e-6)
    assert float(n.scale[2]) == pytest.approx(1e-4)
    assert not np.any(np.asarray(n.constant))
    y = np.asarray(n.normalize(x))
    np.testing.assert_allclose(y[..., :2].reshape(-1, 2).std(0, ddof=1), [1, 1], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(n.unnormalize(y)), x, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="2 samples"):
        Normalizer.fit_mean_std(x[:1, 0])


def test_from_mean_std_floor_and_shape_errors():
    n = Normalizer.from_mean_std([1.0, 2.0], [0.0, 3.0])
    np.testing.assert_allclose(np.asarray(n.scale), [1e-4, 3.0])
    with pytest.raises(ValueError, match="differ"):
        Normalizer.from_mean_std([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="1-D"):
        Normalizer.from_mean_std([[1.0]], [[1.0]])


def test_quantiles_map_to_unit_interval_with_constant_dims():
    q01 = np.array([-2.0, 0.0, 0.5], np.float32)
    q99 = np.array([2.0, 10.0, 0.5], np.float32)  # dim 2 degenerate
    n = Normalizer.from_quantiles(q01, q99)
    np.testing.assert_allclose(np.asarray(n.normalize(q01))[:2], [-1, -1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(n.normalize(q99))[:2], [1, 1], atol=1e-6)
    # reference formula: offset = q01 + rng/2, scale = rng/2 with rng = 1 for constant dims
    np.testing.assert_allclose(np.asarray(n.offset), [0.0, 5.0, 1.0])
    np.testing.assert_allclose(np.asarray(n.scale), [2.0, 5.0, 0.5])
    np.testing.assert_array_equal(np.asarray(n.constant), [False, False, True])
    assert float(n.normalize(q01)[2]) == -1.0
    # constant dims unnormalise to exactly offset - scale = q01, whatever the input
    out = np.asarray(n.unnormalize(np.array([[0.3, 0.0, 123.0]], np.float32)))
    np.testing.assert_allclose(out[0, :2], [0.6, 5.0], rtol=1e-6)
    assert out[0, 2] == 0.5


def test_chain_order_and_round_trip():
    a = Normalizer.from_mean_std([1.0, 2.0], [2.0, 4.0])
    b = Normalizer.from_quantiles([-1.0, 0.0], [3.0, 1.0])
    c = chain(a, b)
    x = np.array([[3.0, 6.0], [-1.0, 0.0]], np.float32)
    np.testing.assert_allclose(np.asarray(c.normalize(x)), np.asarray(b.normalize(a.normalize(x))), rtol=1e-6)
    y = np.array([[0.1, -0.2]], np.float32)
    np.testing.assert_allclose(np.asarray(c.unnormalize(y)), np.asarray(a.unnormalize(b.unnormalize(y))), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(c.unnormalize(c.normalize(x))), x, rtol=1e-5, atol=1e-6)
    # a different order gives a different map
    assert not np.allclose(np.asarray(chain(b, a).normalize(x)), np.asarray(c.normalize(x)))
    with pytest.raises(ValueError, match="different dims"):
        chain(a, Normalizer.identity(3))


def test_fit_chain_research_layout():
    rng = np.random.default_rng(1)
    x = rng.uniform(-3, 5, (200, 4)).astype(np.float32)
    q01, q99 = np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0)
    n = fit_chain(x, q01, q99)
    assert isinstance(n, ChainedNormalizer) and len(n.stages) == 2
    y = np.asarray(n.normalize(x))
    np.testing.assert_allclose(y.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(y.std(0, ddof=1), 1, rtol=1e-4)
    assert isinstance(fit_chain(x), Normalizer)
    with pytest.raises(ValueError, match="both"):
        fit_chain(x, q01=q01)


def test_state_dict_keys_round_trip_and_errors():
    a = Normalizer.from_mean_std([1.0, 2.0], [2.0, 4.0])
    c = chain(Normalizer.from_quantiles([0.0, 1.0], [0.0, 3.0]), a)
    sd = c.state_dict("action_norm.")
    assert sorted(sd) == sorted(f"action_norm.stages.{i}.{k}" for i in range(2)
                                for k in ("offset", "scale", "constant"))
    back = from_state_dict(sd, "action_norm.")
    for s0, s1 in zip(c.stages, back.stages):
        for f in ("offset", "scale", "constant"):
            np.testing.assert_array_equal(np.asarray(getattr(s0, f)), np.asarray(getattr(s1, f)))
    single = from_state_dict(a.state_dict("p."), "p.")
    assert isinstance(single, Normalizer)
    with pytest.raises(KeyError, match="missing"):
        from_state_dict({"p.offset": np.zeros(2), "p.scale": np.ones(2)}, "p.")
    with pytest.raises(KeyError, match="unexpected"):
        from_state_dict({**a.state_dict("p."), "p.bogus": np.zeros(2)}, "p.")


def test_normalizers_are_pytrees_usable_in_jit():
    c = chain(Normalizer.from_mean_std([1.0], [2.0]), Normalizer.from_quantiles([-1.0], [1.0]))
    f = jax.jit(lambda n, x: n.unnormalize(n.normalize(x)))
    np.testing.assert_allclose(np.asarray(f(c, jnp.array([[0.5]]))), [[0.5]], rtol=1e-6)
    assert len(jax.tree.leaves(c)) == 6
