"""The evaluation's split loop against the single program, on the real kitchen (docs/evaluation.md).

    python benchmarks/eval_split.py --config dem.py:tiny --set data.image_size=32 --tasks OpenDrawer,CloseFridge

Builds one random-init policy from a training config, then for each form (``split``: the policy call is one
program shared by the tasks' rollouts; ``single``: the call inside each task's program) lowers, compiles and runs
every task's rollout (``--worlds`` worlds, ``--steps`` control steps, one video world). Prints per task and form
the lowering / compile seconds (with the split policy's share) and the rollout seconds, then per task whether
the outcomes, lengths and video frames of the two forms agree. Use an empty compile cache
(``DEM_JAX_CACHE=<new dir>``) for compile times.
"""
from __future__ import annotations

import argparse
import dataclasses
import time


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="dem.py:tiny", help="training config of the random-init policy")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--tasks", default="OpenDrawer,CloseFridge", help="comma-separated task names")
    ap.add_argument("--worlds", type=int, default=2, help="worlds per rollout")
    ap.add_argument("--resolution", type=int, default=32, help="camera resolution [px]")
    ap.add_argument("--steps", type=int, default=24, help="control steps per rollout")
    args = ap.parse_args(argv)
    if args.worlds < 1 or args.resolution < 8 or args.steps < 1:
        ap.error("--worlds and --steps must be >= 1, --resolution >= 8")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)

    import jax
    import numpy as np

    import envs
    from dem_jax.evaluation import EVAL_SEED_OFFSET
    from dem_jax.evaluation.checkpoint import random_init_policy
    from dem_jax.evaluation.policy_program import PolicyPrograms
    from dem_jax.evaluation.rollout import Rollout
    from dem_jax.evaluation.runner import eval_instructions

    tasks = [t for t in args.tasks.split(",") if t]
    split = random_init_policy(args.config, args.set, seed=0)[0]
    forms = {"split": split, "single": dataclasses.replace(split, obs_only=False)}
    params = split.program_params(None)
    outs = {}
    for form, pol in forms.items():
        programs = PolicyPrograms()
        for task in tasks:
            env = envs.make(task, num_worlds=args.worlds, resolution=args.resolution, render=True,
                            seed_offset=EVAL_SEED_OFFSET)
            state0 = env.reset(jax.random.PRNGKey(0))
            lang = pol.encode(eval_instructions(task, env.instruction(state0), 0, 0))
            key = jax.random.PRNGKey(1)
            ro = Rollout(env, pol, max_steps=args.steps, video_worlds=1, programs=programs)
            t0 = time.perf_counter()
            ro.lower(params, state0, lang, key)
            lower_s = time.perf_counter() - t0
            compile_s = ro.compile(params, state0, lang, key)
            outs[form, task] = out = ro(params, state0, lang, key)
            print(f"{form:6s} {task}: lower {lower_s:.1f} s, compile {compile_s:.1f} s (policy call "
                  f"{ro.policy_compile_s:.1f} s), rollout {out['wall_s']:.2f} s", flush=True)
    for task in tasks:
        a, b = outs["split", task], outs["single", task]
        d = np.abs(a["frames"].astype(np.int32) - b["frames"].astype(np.int32))
        same = all(np.array_equal(a[k], b[k]) for k in ("success", "length"))
        print(f"{task}: outcomes and lengths equal: {same}; frames: {int((d > 0).sum())} of {d.size} values "
              f"differ, by at most {int(d.max())}/255")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
