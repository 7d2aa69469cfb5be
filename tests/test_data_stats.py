"""Normalisation statistics: equal a numpy reference over all frames; constant dims flagged."""
import json

import numpy as np
import pytest

from dem_jax.data import open_dataset
from dem_jax.data.stats import feature_stats, merge_stats
from dem_jax.data.synthetic import make_synthetic_dataset


def test_dataset_stats_equal_numpy_reference(tmp_path):
    make_synthetic_dataset(tmp_path / "ds", num_episodes=5, length=(6, 15), size=16, seed=2)
    ds = open_dataset(tmp_path / "ds")
    stored = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    for key in ("observation.state", "action"):
        x = np.concatenate([ds.read_lowdim(i)[key] for i in range(ds.num_episodes)]).astype(np.float64)
        ref = {"mean": x.mean(0), "std": x.std(0, ddof=1), "min": x.min(0), "max": x.max(0),
               "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}
        for stat, want in ref.items():
            np.testing.assert_allclose(np.asarray(stored[key][stat]), want, atol=1e-6, rtol=0,
                                       err_msg=f"{key}.{stat}")
        assert stored[key]["count"] == [ds.num_frames]
    # the synthetic action keeps dim 4 (control mode) at 0: flagged constant, std 0
    assert stored["action"]["constant"][4] is True and stored["action"]["std"][4] == 0.0
    assert not any(stored["observation.state"]["constant"])


def test_constant_and_degenerate_inputs():
    x = np.zeros((10, 3))
    x[:, 1] = np.arange(10)
    x[:, 2] = 7.5
    st = feature_stats(x)
    assert st["constant"].tolist() == [True, False, True]
    assert st["std"][0] == 0.0 and st["q01"][2] == 7.5 == st["q99"][2]
    one = feature_stats(np.ones((1, 2)))
    assert one["std"].tolist() == [0.0, 0.0] and one["constant"].all()
    with pytest.raises(ValueError, match="need"):
        feature_stats(np.zeros((0, 3)))


def test_merge_is_exact_for_moments():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1, 2, (40, 4)), rng.normal(-1, 0.5, (25, 4))
    merged = merge_stats([feature_stats(a), feature_stats(b)])
    both = np.concatenate([a, b])
    np.testing.assert_allclose(merged["mean"], both.mean(0), atol=1e-12)
    np.testing.assert_allclose(merged["std"], both.std(0, ddof=1), atol=1e-12)
    np.testing.assert_array_equal(merged["min"], both.min(0))
    assert merged["count"].tolist() == [65]


def test_merge_without_quantiles():
    a = feature_stats(np.arange(12.0).reshape(6, 2))
    lerobot_style = {k: a[k] for k in ("mean", "std", "min", "max", "count")}
    merged = merge_stats([lerobot_style])
    assert "q01" not in merged and merged["constant"].tolist() == [False, False]
    np.testing.assert_array_equal(merged["std"], a["std"])
    with pytest.raises(ValueError, match="lack"):
        merge_stats([{"mean": [0.0]}])
