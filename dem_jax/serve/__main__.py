"""The policy server's command line (observation keys, reply, seeds: the package docstring, :mod:`dem_jax.serve`).

    python -m dem_jax.serve --checkpoint runs/dem_tiny [--port 8000] [--host 0.0.0.0] [--step N]
                            [--max-batch 8] [--batch-wait-ms 2]
    python -m dem_jax.serve --random-init dem.py:tiny        # random weights of a training config (timing only)

Prints ``ready: ws://HOST:PORT`` once every padded batch size is compiled and the port listens; serves until
Ctrl-C. A bad checkpoint, config or port is one line on stderr (exit 1).
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import sys

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from envs.argtypes import float_at_least, int_at_least


def parse_args(argv=None) -> argparse.Namespace:
    import dem_jax.serve as package
    p = argparse.ArgumentParser(prog="python -m dem_jax.serve", description=package.__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=package.__doc__)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="training workdir (or its checkpoints/ dir) to serve")
    src.add_argument("--random-init", metavar="CONFIG",
                     help="a training config's network with random weights (e.g. dem.py:tiny): for timing")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for --random-init (repeatable)")
    p.add_argument("--step", type=int_at_least(0), default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--host", default="0.0.0.0", help="interface to listen on (default: all)")
    p.add_argument("--port", type=int_at_least(0, 65535), default=8000, help="TCP port (0: a free one)")
    p.add_argument("--max-batch", type=int_at_least(1), default=8,
                   help="most requests per policy call (padded sizes: powers of two below it, and it)")
    p.add_argument("--batch-wait-ms", type=float_at_least(0.0), default=2.0,
                   help="how long the oldest queued request waits for others to join its call [ms] (never "
                        "longer than until every open connection has one queued)")
    p.add_argument("--no-warmup", action="store_true", help="do not compile the batch sizes before listening")
    a = p.parse_args(argv)
    if a.set and not a.random_init:
        p.error("--set applies to --random-init only")
    if a.step is not None and not a.checkpoint:
        p.error("--step applies to --checkpoint only")
    return a


def load(a: argparse.Namespace):
    """The Policy and extra metadata of the parsed command line; a bad checkpoint / config exits with one line."""
    if a.checkpoint:
        from dem_jax.policy import Policy
        from dem_jax.training.checkpointing import CheckpointError
        try:
            policy = Policy.from_checkpoint(a.checkpoint, a.step)
        except CheckpointError as e:
            sys.exit(f"dem_jax.serve: --checkpoint {a.checkpoint}: {e}")
        return policy, {"step": a.step}
    from dem_jax.evaluation.checkpoint import random_init_policy
    try:
        policy = random_init_policy(a.random_init, a.set)[1]
    except (ValueError, KeyError, FileNotFoundError) as e:
        sys.exit(f"dem_jax.serve: --random-init {a.random_init}: {e}")
    policy.source = f"{a.random_init} (random init)"
    return policy, {"step": None}


def main(argv=None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[serve] %(message)s")
    from dem_jax.serve import PolicyServer
    policy, extra = load(a)
    server = PolicyServer(policy, host=a.host, port=a.port, max_batch=a.max_batch, batch_wait_ms=a.batch_wait_ms,
                          metadata=extra, warmup=not a.no_warmup)
    try:
        asyncio.run(server.serve(on_ready=lambda: print(f"ready: ws://{a.host}:{server.port}", flush=True)))
    except OSError as e:  # the port is taken, the host is not an interface of this machine
        sys.exit(f"dem_jax.serve: cannot listen on {a.host}:{a.port}: {e}")
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
