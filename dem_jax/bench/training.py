"""Benchmark the train step of any config: ``python -m dem_jax.bench.training --config dem.py:tiny``.

Prints (and with ``--json`` writes) the compile time, the mean/median train-step wall time [ms], the peak
device memory (where the backend reports it) and the throughput [samples/s] at the config's global batch over
all visible devices. Data comes from the synthetic source (same shapes as the loader) so the number measures
the step, not video decoding; the batch is built once and re-used. Extra ``--config.key=value`` overrides
apply (e.g. ``--config.batch_size=32``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from envs.argtypes import int_at_least


def run_bench(config, steps: int = 10, warmup: int = 2) -> dict:
    """Time ``steps`` train steps after ``warmup`` (the first includes compilation). Returns the numbers."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from dem_jax.training import sharding, trainer

    with config.unlocked():
        config.data.source = "synthetic"
    parts = trainer.setup(config)
    mesh, step_fn = parts["mesh"], parts["step_fn"]
    params, opt_state, consts, rng = parts["params"], parts["opt_state"], parts["consts"], parts["rng"]
    batch = sharding.shard_batch(next(parts["source"]), mesh)
    t0 = time.perf_counter()
    params, opt_state, m = step_fn(params, opt_state, consts, batch, rng, jnp.int32(0))
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    for i in range(1, warmup):
        params, opt_state, m = step_fn(params, opt_state, consts, batch, rng, jnp.int32(i))
    jax.block_until_ready(m)
    times = []
    for i in range(steps):
        t = time.perf_counter()
        params, opt_state, m = step_fn(params, opt_state, consts, batch, rng, jnp.int32(warmup + i))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    times = np.asarray(times)
    stats = getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}
    return {"peak_device_memory_gib": round(stats["peak_bytes_in_use"] / 2**30, 2) if "peak_bytes_in_use" in stats
            else None,"devices": jax.device_count(), "platform": jax.devices()[0].platform,
            "device_kind": jax.devices()[0].device_kind, "global_batch": int(config.batch_size),
            "first_step_s (compile+run)": round(compile_s, 2), "step_ms_mean": round(1e3 * times.mean(), 2),
            "step_ms_median": round(1e3 * float(np.median(times)), 2), "step_ms_min": round(1e3 * times.min(), 2),
            "samples_per_s": round(config.batch_size / float(np.median(times)), 2),
            "params_per_group": trainer.count_by_group(params, parts["labels"]),
            "loss_last": float(m["loss"])}


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked: the config loads with its ``--config.*`` overrides (``overrides``) and passes
    ``check_config`` (``loaded``: the ConfigDict); anything bad is a usage error (exit 2). Nothing is built."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="config[:variant], e.g. dem.py:tiny")
    p.add_argument("--steps", type=int_at_least(1), default=10, help="timed steps")
    p.add_argument("--warmup", type=int_at_least(1), default=2, help="untimed steps (the first compiles)")
    p.add_argument("--json", default="", help="also write the result to this JSON file")
    known, rest = p.parse_known_args(argv)
    overrides = []
    for a in rest:
        if not a.startswith("--config."):
            p.error(f"unrecognised argument {a!r}")
        overrides.append(a[len("--config."):])
    import dem_jax  # noqa: F401  (XLA flags before jax starts)
    from dem_jax.training.config_check import check_config
    from dem_jax.training.config_loader import ConfigKeyError, load_config
    try:
        config = load_config(known.config, overrides)
        check_config(config)
    except (ConfigKeyError, FileNotFoundError, ValueError) as e:  # ConfigError is a ValueError
        p.error(str(e))
    with config.unlocked():
        config.log.progress = False
    known.overrides, known.loaded = overrides, config
    return known


def main(argv=None) -> int:
    args = parse_args(argv)
    from dem_jax.training.config_check import ConfigError
    try:
        result = {"config": args.config, "overrides": args.overrides,
                  **run_bench(args.loaded, steps=args.steps, warmup=args.warmup)}
    except ConfigError as e:  # what only the builders know (an unknown head, a batch the devices do not divide)
        sys.exit(f"python -m dem_jax.bench.training: {e}")
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
