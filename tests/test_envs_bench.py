"""envs.bench: the throughput script's figures and its reproducibility check (no timings asserted)."""
import pytest

from envs import bench


@pytest.mark.slow
def test_bench_reports_rates_and_a_zero_repeat_difference_on_cpu():
    r = bench.bench("OpenDrawer", worlds=2, resolution=32, steps=2, impl="jax", physics_only=True)
    assert r["render_steps_per_s"] is None and r["physics_steps_per_s"] > 0 and r["worlds"] == 2
    # two physics passes from the same state with the same actions: identical on the CPU
    assert r["repeat_max_abs_dqpos"] == 0.0
