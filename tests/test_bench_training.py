"""The train-step benchmark (python -m dem_jax.bench.training) and the training's ConvNeXt depthwise switch."""
import jax
import numpy as np

from dem_jax.bench.training import run_bench
from dem_jax.model import DEMModel
from dem_jax.training import trainer
from dem_jax.training.config_loader import load_config


def test_run_bench_times_the_train_step():
    """run_bench builds the config's train step, times it and counts the params of each optimizer group."""
    out = run_bench(load_config("dem.py:test", []), steps=2, warmup=1)
    assert out["global_batch"] == 4 and out["platform"] == "cpu"
    assert 0 < out["step_ms_min"] <= out["step_ms_median"]
    assert np.isfinite(out["loss_last"])
    groups = out["params_per_group"]
    assert set(groups) >= {"head", "vision"} and min(groups.values()) > 0


def test_vision_depthwise_switch_keeps_the_loss():
    """model.vision_depthwise="taps" trains the same ConvNeXt params as the default grouped conv: same loss."""
    config = load_config("dem.py:test", [])
    parts = trainer.setup(config)
    assert parts["model"].vision.module.depthwise == "conv"
    taps = DEMModel.from_config(load_config("dem.py:test", ["model.vision_depthwise=taps"]),
                                language=parts["model"].language)
    assert taps.vision.module.depthwise == "taps"
    batch = next(parts["source"])
    rng = jax.random.key(1)
    want, _ = parts["model"].compute_loss(parts["params"], parts["consts"], batch, rng)
    got, _ = taps.compute_loss(parts["params"], parts["consts"], batch, rng)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-5)
