"""Evaluation throughput and memory over repeated evaluations (prints numbers; asserts nothing).

    python -m dem_jax.bench.evaluation --tasks OpenDrawer,NavigateKitchen --episodes 16 --resolution 64 \
        --repeats 5 [--policy expert]     # or --checkpoint runs/tiny

Without ``--checkpoint`` / ``--policy`` the policy is the ``dem.py:tiny`` architecture (test ConvNeXt,
MiniLM tokens, 128-d head, chunk 16) with random weights: the speed of the trained tiny policy. One
``Evaluator`` runs ``--repeats`` evaluations with fresh params each time (the training-hook pattern) and
prints per repeat: wall time (compile included on the first), execution time, world-steps/s, policy-call
latency, host RSS now / peak (psutil / resource) and device memory in use / peak (``memory_stats``).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import dem_jax  # noqa: F401  (XLA flags first)
from envs.argtypes import int_at_least, parsed_tasks


def _host_mb() -> tuple[float, float]:
    import psutil
    now = psutil.Process().memory_info().rss / 2 ** 20
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return now, peak


def _device_mb():
    import jax
    stats = jax.devices()[0].memory_stats()
    if not stats:
        return None, None
    return stats.get("bytes_in_use", 0) / 2 ** 20, stats.get("peak_bytes_in_use", 0) / 2 ** 20


def tiny_policy(image_size: int, seed: int = 0):
    """(PolicyFn, TrainModel) of the dem.py:tiny architecture with random weights."""
    from dem_jax.evaluation.checkpoint import random_init_policy
    return random_init_policy("dem.py:tiny", [f"data.image_size={image_size}"], seed, name="tiny (random)")


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); ``tasks``: a list."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="OpenDrawer,NavigateKitchen")
    p.add_argument("--episodes", type=int_at_least(1), default=16)
    p.add_argument("--num-envs", type=int_at_least(1), default=16)
    p.add_argument("--resolution", type=int_at_least(8), default=64)
    p.add_argument("--max-steps", type=int_at_least(1), default=None)
    p.add_argument("--replan", type=int_at_least(1), default=None)
    p.add_argument("--repeats", type=int_at_least(1), default=5)
    p.add_argument("--out", default=None, help="write the first repeat's results.json / results.md here")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", default=None)
    src.add_argument("--policy", choices=("expert", "random", "zero"), default=None)
    args = p.parse_args(argv)
    import envs
    args.tasks = parsed_tasks(p, args.tasks, envs.TASKS)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    from dem_jax.evaluation import Evaluator, load_policy
    from dem_jax.training.checkpointing import CheckpointError

    try:
        if args.policy:
            policy = args.policy
        else:
            policy = load_policy(args.checkpoint) if args.checkpoint else tiny_policy(args.resolution)[0]
    except CheckpointError as e:
        sys.exit(f"python -m dem_jax.bench.evaluation: --checkpoint {args.checkpoint}: {e}")
    except ValueError as e:  # the tiny policy rejects the settings, e.g. a --resolution off its stride
        sys.exit(f"python -m dem_jax.bench.evaluation: {e}")

    def make_params(i):  # fresh params per repeat, as a training hook sees them
        if args.policy:
            return None
        return jax.tree.map(lambda x: x * (1.0 + 1e-3 * i), policy.params)
    ev = Evaluator(policy, tasks=args.tasks, episodes=args.episodes, num_envs=args.num_envs,
                   resolution=args.resolution, replan=args.replan, max_steps=args.max_steps, log=None)
    rows = []
    for i in range(args.repeats):
        params = make_params(i)
        t0 = time.perf_counter()
        r = ev.run(params, step=i)
        wall = time.perf_counter() - t0
        if i == 0 and args.out:
            import envs
            from dem_jax.evaluation import write_reports
            write_reports(r, args.out, envs.CATEGORIES, implemented=envs.TASKS)
        host_now, host_peak = _host_mb()
        dev_now, dev_peak = _device_mb()
        lat = [e["policy_ms_median"] for e in r["tasks"].values() if e["policy_ms_median"] is not None]
        row = {"repeat": i, "wall_s": round(wall, 2), "exec_s": round(r["totals"]["wall_s"], 2),
               "compile_s": round(r["totals"]["compile_s"], 2), "world_steps": r["totals"]["world_steps"],
               "steps_per_s": round(r["totals"]["steps_per_s"] or 0, 1),
               "episode_steps": sum(sum(e["episode_length"]) for e in r["tasks"].values()),
               "policy_ms_median": round(sum(lat) / len(lat), 3) if lat else None,
               "success": {t: e["success_rate"] for t, e in r["tasks"].items()},
               "host_rss_mb": round(host_now, 1), "host_peak_rss_mb": round(host_peak, 1),
               "device_mb": dev_now and round(dev_now, 1), "device_peak_mb": dev_peak and round(dev_peak, 1),
               "compiled_programs": ev.num_compiled}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps({"device": str(jax.devices()[0]), "tasks": args.tasks, "episodes": args.episodes,
                      "resolution": args.resolution, "rss_growth_mb_after_first":
                      round(rows[-1]["host_rss_mb"] - rows[0]["host_rss_mb"], 1) if rows else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
