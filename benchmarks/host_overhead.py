"""Host time of one policy call: how long ``Policy.act`` takes to return (dispatch only; the result is awaited
afterwards, outside the timing) next to the bare jitted call with the same, already prepared arguments.

On a GPU this host time comes before the first kernel, so it is part of the latency ``dem_jax.bench latency``
reports. Packed weights (the default) as in the benchmark; cached row on ``--config`` (default full), per-step row
on the small config (its language encoder compiles quickly on a CPU).

    python benchmarks/host_overhead.py [--config full|small] [--calls 20] [--repeats 3]
"""
import argparse
import statistics
import time

import jax
import numpy as np

from envs.argtypes import int_at_least
from dem_jax.bench.latency import INSTRUCTION, bench_policy


def host_ms(fn, calls: int) -> float:
    """Median ms until ``fn()`` returns, over ``calls`` calls, each result awaited after the clock stops."""
    ts = []
    for i in range(calls):
        t0 = time.perf_counter()
        out = fn(i)
        ts.append(time.perf_counter() - t0)
        jax.block_until_ready(out)
    return 1e3 * statistics.median(ts)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value is a usage error, exit 2)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", choices=("full", "small"), default="full", help="config of the cached row")
    ap.add_argument("--calls", type=int_at_least(1), default=20, help="calls per median")
    ap.add_argument("--repeats", type=int_at_least(1), default=3, help="medians per row")
    return ap.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    print(f"device {jax.devices()[0]}")
    for per_step, name in ((False, args.config), (True, "small")):
        pol = bench_policy(name, per_step=per_step, packed=True)
        c = pol.config
        imgs = jax.device_put(np.zeros((1, c.num_cameras, c.image_size, c.image_size, 3), np.uint8))
        state = jax.device_put(np.zeros((1, c.proprio_dim), np.float32))
        keys = list(jax.random.split(jax.random.key(0), args.calls))
        pol.act(imgs, state, INSTRUCTION, rng=keys[0]).block_until_ready()  # compile
        fn, inputs = pol.act_function, pol.act_inputs(imgs, state, INSTRUCTION, rng=keys[0])

        def bare(i):
            return fn(**{**inputs, "key": keys[i]})
        row = "per-step" if per_step else "cached"
        for _ in range(args.repeats):
            act = host_ms(lambda i: pol.act(imgs, state, INSTRUCTION, rng=keys[i]), args.calls)
            print(f"{row} ({name}): Policy.act returns after {act:.3f} ms, the bare jitted call after "
                  f"{host_ms(bare, args.calls):.3f} ms (median of {args.calls})", flush=True)


if __name__ == "__main__":
    main()
