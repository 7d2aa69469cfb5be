"""Collect scripted-expert demonstrations into LeRobot datasets (one dataset per task; v3.0, or --format v2.1).

    python -m dem_jax.data.collect --tasks all --episodes 500 --out data/kitchen --resolution 64 --num-worlds 64

Every task is collected from ONE mixed env by default (``envs.make(list_of_tasks)``: one kitchen model and one
compile of reset / step / expert for all tasks); ``--num-worlds`` is then the batch of all tasks together, split
over the tasks still short of ``--episodes``. ``--per-task`` builds one env per task instead, one task after
another (``--num-worlds`` per task; its own compiles and key stream). Per control step the recorder keeps both
camera images (uint8), the 16-D state, the 12-D action, reward / done; the writer adds timestamps and task /
episode / frame indices. A world's episode ends at the step after which ``metrics["success"]`` first holds (kept)
or at ``done`` / the horizon without success (dropped). Each kept episode stores one sampled *training*
paraphrase as its task description and the task name in ``annotation.human.task_name``. ``--encode-threads``
(default: one per core) records the worlds' frames of each step in parallel (the same files); ``--preset`` is
libx264's speed preset (ultrafast: less host time per frame, more bytes). ``--perturb`` / ``--perturb-arm``
(DART-style recovery data): the env steps the expert's action plus a random offset held for ``PERTURB_HOLD`` steps
while the dataset records the expert's own action, so the demonstrations include states off the expert's path
with the action that leads back.

Resumable (dem_jax/data/collect_loop.py): a re-run continues from the episodes already committed and never
repeats a batch; ``--max-minutes`` ends a run early on purpose (no batch starts after it, the summaries print).
Finished tasks get meta/stats.json. Everything the env must provide is the `envs` contract of docs/interfaces.md.
From Python (what train.py's ``data.generate_if_missing`` calls): :func:`collect`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from envs.argtypes import float_at_least, int_at_least, parsed_tasks
from dem_jax.data.collect_loop import GIVE_UP, GaveUp, collect_env
from dem_jax.data.lerobot import FORMATS
from dem_jax.data.video import PRESETS

PERTURB_HOLD = 10   # control steps (0.5 s) a --perturb offset is held before the next is drawn


def perturbed(expert_act, base: float, arm: float, hold: int = PERTURB_HOLD):
    """``act(state, key) -> (recorded, executed)`` for :func:`dem_jax.data.recording.record_batch`: recorded is
    ``expert_act``'s action [N, 12]; executed adds N(0, base^2) to the base velocities (0:3) and N(0, arm^2) to the
    ee position delta (5:8), in action units, clipped to [-1, 1]. Each world's offset is drawn from its own seed
    and ``step // hold`` (constant for ``hold`` steps), so a re-run perturbs the same way."""
    import jax
    import jax.numpy as jnp
    scale = jnp.zeros(12).at[0:3].set(base).at[5:8].set(arm)

    def act(state, key):
        a = jnp.asarray(expert_act(state, key))
        keys = jax.vmap(lambda s, t: jax.random.fold_in(jax.random.PRNGKey(s), t // hold))(
            state.info["seed"], state.info["step"])
        noise = jax.vmap(lambda k: jax.random.normal(k, (12,)))(keys) * scale
        return a, a.at[:, 0:3].set(jnp.clip(a[:, 0:3] + noise[:, 0:3], -1, 1)).at[:, 5:8].set(
            jnp.clip(a[:, 5:8] + noise[:, 5:8], -1, 1))
    return act


def collect(tasks: list[str], out: str | Path, *, episodes: int, resolution: int, num_worlds: int,
            mixed: bool = True, seed: int = 0, crf: int = 10, pix_fmt: str = "auto", preset: str = "veryfast",
            max_batches: int | None = None, max_minutes: float | None = None, patience: float = 2.0,
            give_up: int = GIVE_UP, encode_threads: int = 0, progress: bool = True,
            stop: threading.Event | None = None, dataset_format: str | None = None, perturb: float = 0.0,
            perturb_arm: float = 0.0) -> list[dict]:
    """Collect ``episodes`` demonstrations of each of ``tasks`` (names in ``envs.TASKS``) into ``<out>/<Task>``.

    ``mixed``: one env over all tasks with ``num_worlds`` worlds in all (else one env per task, ``num_worlds``
    each, one task after another). ``resolution``: camera images S x S px. ``max_minutes``: no batch starts after
    this many minutes (then ``stop``, if given, is set). ``encode_threads``: recording threads (0: one per core).
    ``perturb`` / ``perturb_arm``: :func:`perturbed`'s offsets (0: the expert's actions are stepped as recorded).
    The rest: :func:`collect_env`'s.
    Returns one summary per collected task (tasks left unstarted by ``max_minutes`` have none). Raises
    :class:`GaveUp` when a task's expert keeps failing (the episodes kept so far are saved).
    """
    import jax

    import envs

    unknown = [t for t in tasks if t not in envs.TASKS]
    if unknown or not tasks:
        raise ValueError(f"collect: unknown task(s) {unknown or tasks}; known: {', '.join(envs.TASKS)}")
    stop = stop or threading.Event()   # --max-minutes passed: no task starts a new batch (nor a task its first)
    timer = threading.Timer(60 * max_minutes, stop.set) if max_minutes else None
    n_encode = encode_threads or os.cpu_count() or 1
    pool = ThreadPoolExecutor(max_workers=n_encode, thread_name_prefix="encode") if n_encode > 1 else None
    kw = dict(seed=seed, crf=crf, pix_fmt=pix_fmt, preset=preset, max_batches=max_batches, progress=progress,
              patience=patience, stop=stop, encode_pool=pool, give_up=give_up, dataset_format=dataset_format)
    summaries = []
    try:
        if timer is not None:
            timer.daemon = True
            timer.start()
        forms = [list(tasks)] if mixed else [[t] for t in tasks]
        for names in forms:
            if stop.is_set():
                break
            env = envs.make(names if mixed else names[0], num_worlds=num_worlds, resolution=resolution,
                            render=True)
            act = envs.expert(env).act
            act = jax.jit(perturbed(act, perturb, perturb_arm) if perturb or perturb_arm else act)
            summaries += collect_env(names, env, act, out, episodes, resolution,
                                     mixed=mixed, task_id=list(envs.TASKS).index(names[0]), **kw)
            for s in summaries[-len(names):]:
                if progress:
                    print(json.dumps(s), flush=True)
    finally:
        if timer is not None:
            timer.cancel()
        if pool is not None:
            pool.shutdown(wait=True)
    return summaries


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); ``tasks``: a list."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
    p.add_argument("--episodes", type=int_at_least(1), default=500, help="successful episodes per task")
    p.add_argument("--out", default="data/kitchen", help="output root (one dataset per task)")
    p.add_argument("--resolution", type=int_at_least(8), default=64, help="camera resolution S (S x S)")
    p.add_argument("--num-worlds", type=int_at_least(1), default=64,
                   help="worlds per batch: of all tasks together (per task with --per-task)")
    p.add_argument("--per-task", action="store_true",
                   help="one env per task, one task after another (its own compile), instead of one mixed env")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crf", type=int_at_least(0, 51), default=10,
                   help="H.264 constant rate factor, 0-51 (lower = better)")
    p.add_argument("--preset", default="veryfast", choices=PRESETS,
                   help="libx264 speed preset: ultrafast records a 256^2 render in 35-50%% less host time and "
                        "decodes faster, in ~1.9x the bytes (docs/data.md)")
    p.add_argument("--pix-fmt", default="auto", choices=("auto", "yuv420p", "yuv444p"),
                   help="auto: yuv420p (H.264 High: browsers and every LeRobot decoder play it); yuv444p keeps more "
                        "chroma at small sizes but browsers often cannot play it (docs/data.md)")
    p.add_argument("--format", default=None, choices=FORMATS,
                   help="LeRobot dataset format of new datasets (default v3.0, what lerobot>=0.4 reads; an existing "
                        "dataset is resumed in its own format)")
    p.add_argument("--max-batches", type=int_at_least(1), default=None, help="stop each env after N batches")
    p.add_argument("--max-minutes", type=float_at_least(0.0, strict=True), default=None,
                   help="start no new batch after this many minutes (the batch in flight finishes and the "
                        "summaries print; a re-run resumes)")
    p.add_argument("--patience", type=float_at_least(0.0), default=2.0,
                   help="drop the last quarter of a task's worlds in a batch once they run longer than this "
                        "factor x its longest kept episode (0: run all to the horizon)")
    p.add_argument("--give-up", type=int_at_least(0), default=GIVE_UP,
                   help="fail once a task's last N episodes (whole batches) kept none: its expert does not solve "
                        "it here (the episodes kept before stay; 0: never)")
    p.add_argument("--perturb", type=float_at_least(0.0), default=0.0,
                   help="std of a random offset (action units: m/s, x1.5 rad/s for yaw) added to the base "
                        "velocities the env steps, held for 10 steps; the recorded action stays the expert's")
    p.add_argument("--perturb-arm", type=float_at_least(0.0), default=0.0,
                   help="the same for the ee position delta (1.0 = 5 cm per step)")
    p.add_argument("--encode-threads", type=int_at_least(0), default=0,
                   help="threads recording the worlds' frames of a step in parallel (0: one per CPU core; "
                        "1: one world after another; the same files either way)")
    args = p.parse_args(argv)
    import envs
    args.tasks = parsed_tasks(p, args.tasks, envs.TASKS)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t0, timed_out = time.time(), threading.Event()
    try:
        summaries = collect(args.tasks, args.out, episodes=args.episodes, resolution=args.resolution,
                            num_worlds=args.num_worlds, mixed=not args.per_task, seed=args.seed, crf=args.crf,
                            pix_fmt=args.pix_fmt, preset=args.preset, max_batches=args.max_batches,
                            max_minutes=args.max_minutes, patience=args.patience, give_up=args.give_up,
                            encode_threads=args.encode_threads, stop=timed_out, dataset_format=args.format,
                            perturb=args.perturb, perturb_arm=args.perturb_arm)
    except GaveUp as e:
        print(f"dem_jax.data.collect: {e}", file=sys.stderr)
        return 1
    total = sum(s["new_episodes"] for s in summaries)
    wall = time.time() - t0
    share = summaries[:1] if not args.per_task else summaries   # a mixed env's tasks share one timing
    print(json.dumps({"new_episodes": total, "seconds": round(wall, 1), "mixed": not args.per_task,
                      "tasks_collected": len(summaries),
                      "stopped_by_time": timed_out.is_set(),
                      "episodes_per_min": round(60 * total / max(wall, 1e-9), 2),
                      **{k: round(sum(s[k] for s in share), 1) for k in ("sim_s", "record_s")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
