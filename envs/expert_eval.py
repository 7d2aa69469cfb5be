"""Scripted-expert success table: `python -m envs.expert_eval --tasks OpenDrawer,TurnOnSinkFaucet --seeds 208`.

Per task: N randomised kitchens (batches of `--batch` worlds), success false at reset, expert rollout until every
world has succeeded or `--max-steps` / the task horizon; prints success rate, NaN check, steps.
Physics only (render off): the predicates use privileged state.
"""
from __future__ import annotations

import argparse
import time

import envs  # noqa: F401  (configures XLA before jax)
import jax
import jax.numpy as jp
import numpy as np

from envs.argtypes import int_at_least, parsed_tasks


def evaluate(task: str, seeds: int, max_steps: int, seed: int = 0, batch: int | None = None) -> dict:
    """Expert success over ``seeds`` kitchens, run as batches of ``batch`` worlds (default: one batch).

    Batch b resets with ``PRNGKey(seed + 2b)`` and draws expert noise from ``PRNGKey(seed + 2b + 1)``,
    the key chain ``evaluate.py --policy expert --num-envs <batch>`` uses. On CPU, batches beyond 16 used to
    stall XLA:CPU's thread pool; `envs.runtime` sizes the pool against that (docs/kitchen.md).
    """
    batch = min(batch or seeds, seeds)
    if seeds % batch:
        raise ValueError(f"--seeds {seeds} must be a multiple of --batch {batch}")
    env = envs.make(task, num_worlds=batch, render=False)
    ex = envs.expert(env)
    t0 = time.time()
    succ, succ_reset, nan, used = [], [], False, 0
    steps = min(max_steps, env.horizon)
    for b in range(seeds // batch):
        s = env.reset(jax.random.PRNGKey(seed + 2 * b))
        succ_reset.append(np.asarray(s.metrics["success"]))
        rng = jax.random.PRNGKey(seed + 2 * b + 1)
        for i in range(steps):
            rng, k = jax.random.split(rng)
            s = env.step_physics(s, ex.act(s, k))
            if i % 25 == 0:
                nan |= bool(jp.isnan(s.data.qpos).any())
                if bool(s.metrics["success_ever"].all()):
                    break
        nan |= bool(jp.isnan(s.data.qpos).any())
        succ.append(np.asarray(s.metrics["success_ever"]))
        used = max(used, i + 1)
    succ, succ_reset = np.concatenate(succ), np.concatenate(succ_reset)
    return dict(task=task, n=seeds, success=float(succ.mean()), success_at_reset=float(succ_reset.mean()),
                nan=nan, steps=used, seconds=time.time() - t0)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); ``tasks``: a list."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--tasks", default=",".join(sorted(envs.TASKS)),
                   help="comma-separated task names (default: every implemented task) or 'all'")
    p.add_argument("--seeds", type=int_at_least(1), default=208, help="kitchens per task (13 batches of 16)")
    p.add_argument("--max-steps", type=int_at_least(1), default=400, help="cap on control steps per batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int_at_least(1), default=16, help="worlds per batch (seeds must be a multiple)")
    a = p.parse_args(argv)
    a.tasks = parsed_tasks(p, a.tasks, envs.TASKS)
    if a.seeds % min(a.batch, a.seeds):
        p.error(f"--seeds {a.seeds} must be a multiple of --batch {a.batch}")
    return a


def main(argv=None):
    a = parse_args(argv)
    print("| task | category | worlds | expert success | success at reset | NaN | steps | s |")
    print("|---|---|---|---|---|---|---|---|")
    for t in a.tasks:
        r = evaluate(t, a.seeds, a.max_steps, a.seed, a.batch)
        print(f"| {t} | {envs.TASKS[t].category} | {r['n']} | {r['success']:.3f} | "
              f"{r['success_at_reset']:.3f} | {r['nan']} | {r['steps']} | {r['seconds']:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
