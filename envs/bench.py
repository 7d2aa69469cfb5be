"""Throughput: `python -m envs.bench --worlds 16 --resolution 64 --steps 48`.

Prints control steps/s (and world-steps/s) with both cameras rendered every 8 control steps, and
physics-only control steps/s. Compile time is excluded (one warm-up pass). Not a test.
"""
from __future__ import annotations

import argparse
import time

import envs  # noqa: F401  (configures XLA before jax)
import jax


def bench(task: str, worlds: int, resolution: int, steps: int, render_every: int = 8, impl: str | None = None,
          physics_only: bool = False) -> dict:
    """Control steps/s with cameras every ``render_every`` steps (None if ``physics_only``) and physics only."""
    impl = impl or envs.registry.default_impl()
    env = envs.make(task, num_worlds=worlds, resolution=resolution, render=not physics_only, impl=impl)
    ex = envs.expert(env)
    s = env.reset(jax.random.PRNGKey(0))
    a = ex.act(s, jax.random.PRNGKey(1))
    t0 = time.perf_counter()
    jax.block_until_ready(env.step_physics(s, a) if physics_only else (env.step(s, a), env.step_physics(s, a)))
    compile_s = time.perf_counter() - t0  # reset above is compiled separately

    def run(with_render: bool) -> float:
        st = s
        t = time.perf_counter()
        for i in range(steps):
            act = ex.act(st, jax.random.PRNGKey(i))
            render_now = with_render and (i % render_every == render_every - 1)
            st = env.step(st, act) if render_now else env.step_physics(st, act)
        jax.block_until_ready(st)
        return steps / (time.perf_counter() - t)

    r = None if physics_only else run(True)
    p = run(False)
    return dict(render_steps_per_s=r, physics_steps_per_s=p, worlds=worlds, first_step_s=compile_s, impl=impl)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="OpenDrawer")
    p.add_argument("--worlds", type=int, default=16)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--steps", type=int, default=48)
    p.add_argument("--impl", choices=("jax", "warp"), default=None,
                   help="MJX physics implementation (default: envs.registry.default_impl(): $DEM_JAX_MJX_IMPL or jax)")
    p.add_argument("--physics-only", action="store_true", help="no cameras (skips the rendering row)")
    a = p.parse_args()
    r = bench(a.task, a.worlds, a.resolution, a.steps, impl=a.impl, physics_only=a.physics_only)
    w = r["worlds"]
    dev = jax.devices()[0]
    print(f"{a.task}: {w} worlds, {a.resolution}^2, impl={r['impl']}, {dev.platform}:{getattr(dev, 'device_kind', '')}, "
          f"first step {r['first_step_s']:.1f} s")
    if r["render_steps_per_s"] is not None:
        print(f"  control steps/s, 2 cameras every 8 steps: {r['render_steps_per_s']:.2f} "
              f"({r['render_steps_per_s'] * w:.0f} world-steps/s)")
    print(f"  control steps/s, physics only:            {r['physics_steps_per_s']:.2f} "
          f"({r['physics_steps_per_s'] * w:.0f} world-steps/s)")


if __name__ == "__main__":
    main()
