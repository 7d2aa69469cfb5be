"""Throughput: `python -m envs.bench --worlds 16 --resolution 64 --steps 48`.

Prints control steps/s (and world-steps/s) with both cameras rendered every 8 control steps, and
physics-only control steps/s. Compile time is excluded (one warm-up pass). Not a test. The physics-only
pass runs twice from the same state with the same actions' keys; the largest |qpos| difference between the
two end states (radians / metres) tells whether the impl is bit-reproducible on this device (MuJoCo Warp's GPU
collision uses atomics).
"""
from __future__ import annotations

import argparse
import time

import envs  # noqa: F401  (configures XLA before jax)
import jax
import jax.numpy as jnp

from envs.argtypes import int_at_least, parsed_tasks


def bench(task: str, worlds: int, resolution: int, steps: int, render_every: int = 8, impl: str | None = None,
          physics_only: bool = False) -> dict:
    """Control steps/s with cameras every ``render_every`` steps (None if ``physics_only``) and physics only,
    plus ``repeat_max_abs_dqpos``: max |qpos| difference between two identical physics-only passes."""
    impl = impl or envs.registry.default_impl()
    env = envs.make(task, num_worlds=worlds, resolution=resolution, render=not physics_only, impl=impl)
    ex = envs.expert(env)
    s = env.reset(jax.random.PRNGKey(0))
    a = ex.act(s, jax.random.PRNGKey(1))
    t0 = time.perf_counter()
    jax.block_until_ready(env.step_physics(s, a) if physics_only else (env.step(s, a), env.step_physics(s, a)))
    compile_s = time.perf_counter() - t0  # reset above is compiled separately

    def run(with_render: bool):
        st = s
        t = time.perf_counter()
        for i in range(steps):
            act = ex.act(st, jax.random.PRNGKey(i))
            render_now = with_render and (i % render_every == render_every - 1)
            st = env.step(st, act) if render_now else env.step_physics(st, act)
        jax.block_until_ready(st)
        return steps / (time.perf_counter() - t), st

    r = None if physics_only else run(True)[0]
    p, end1 = run(False)
    _, end2 = run(False)
    dq = float(jnp.max(jnp.abs(end1.data.qpos - end2.data.qpos)))
    return dict(render_steps_per_s=r, physics_steps_per_s=p, worlds=worlds, first_step_s=compile_s, impl=impl,
                repeat_max_abs_dqpos=dq)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); nothing is built."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="OpenDrawer")
    p.add_argument("--worlds", type=int_at_least(1), default=16)
    p.add_argument("--resolution", type=int_at_least(8), default=64, help="camera resolution S (S x S px)")
    p.add_argument("--steps", type=int_at_least(1), default=48, help="timed control steps per pass")
    p.add_argument("--impl", choices=("jax", "warp"), default=None,
                   help="MJX physics implementation (default: envs.registry.default_impl(): $DEM_JAX_MJX_IMPL or jax)")
    p.add_argument("--physics-only", action="store_true", help="no cameras (skips the rendering row)")
    a = p.parse_args(argv)
    parsed_tasks(p, [a.task], envs.TASKS)
    return a


def main(argv=None):
    a = parse_args(argv)
    r = bench(a.task, a.worlds, a.resolution, a.steps, impl=a.impl, physics_only=a.physics_only)
    w = r["worlds"]
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", "")
    print(f"{a.task}: {w} worlds, {a.resolution}^2, impl={r['impl']}, {dev.platform}:{kind}, "
          f"first step {r['first_step_s']:.1f} s")
    if r["render_steps_per_s"] is not None:
        print(f"  control steps/s, 2 cameras every 8 steps: {r['render_steps_per_s']:.2f} "
              f"({r['render_steps_per_s'] * w:.0f} world-steps/s)")
    print(f"  control steps/s, physics only:            {r['physics_steps_per_s']:.2f} "
          f"({r['physics_steps_per_s'] * w:.0f} world-steps/s)")
    print(f"  same run twice, max |qpos difference|:    {r['repeat_max_abs_dqpos']:.3g}"
          f"{' (bit-reproducible)' if r['repeat_max_abs_dqpos'] == 0 else ''}")


if __name__ == "__main__":
    main()
