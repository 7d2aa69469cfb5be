"""``envs.collect --mixed``: every task's demonstrations from ONE env and its compiled programs.

The tasks share a mixed env (``envs.make(list_of_tasks)``: one kitchen model, one reset / step / expert program
for all), so a collection compiles once instead of once per task. Each batch of ``num_worlds`` worlds is split
over the tasks that still need episodes (world w does the w mod T'-th of those T' tasks); world w's episode
goes to its task's dataset, ``<out>/<Task>``, with the layout, resume and crash safety of a per-task
collection (envs/collect.py): every task's meta/collect.json holds the shared batch counter, so a re-run (mixed
or not) never repeats a batch. The batches draw their keys from their own stream (``MIXED_STREAM``), not from
the per-task ones, so a dataset may hold both kinds of batches without repeated layouts.
"""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from dem_jax.data.writer import kitchen_features
from envs.recording import record_batch
from envs.refill import Refill

MIXED_STREAM = 1 << 20   # jax.random.fold_in(PRNGKey(seed), MIXED_STREAM): the mixed batches' keys (task ids < it)


def world_tasks(unfinished: list[str], n: int) -> list[str]:
    """The task of each of ``n`` worlds: world w does ``unfinished[w mod len(unfinished)]``."""
    if not unfinished:
        raise ValueError("world_tasks: no task left")
    return [unfinished[w % len(unfinished)] for w in range(n)]


def collect_mixed(tasks: list[str], env, act, out: str | Path, episodes: int, resolution: int, seed: int = 0,
                  crf: int = 10, pix_fmt: str = "auto", preset: str = "veryfast", max_batches: int | None = None,
                  progress: bool = True, patience: float = 2.0, stop: threading.Event | None = None,
                  encode_pool=None, device_planes: bool = False, encoders=None,
                  refill: bool = False, give_up: int | None = None,
                  dataset_format: str | None = None) -> tuple[list[dict], dict]:
    """Collect ``tasks`` (the env's tasks, in its order) into ``<out>/<task>`` until each holds ``episodes``.

    ``env`` is a mixed env over ``tasks`` whose ``reset(key, task_ids=...)`` takes each world's task index;
    ``act`` its expert. ``refill``: a finished world starts its next episode in place (envs/refill.py; the env
    needs ``step_refill``), so a batch runs until every quota is met; ``stop`` then also ends the batch in flight
    (no new episode starts); ``give_up`` applies per task (default ``envs.collect.GIVE_UP``). The other arguments
    are :func:`envs.collect.collect_task`'s. Returns (one summary per task as collect_task gives, without ``sim_s``
    / ``record_s``; the batches' shared ``{"sim_s", "record_s"}``).
    """
    import jax
    import jax.numpy as jnp

    from envs.collect import GIVE_UP, _progress, _step_hook, auto_pix_fmt, check_give_up, open_dataset, save_progress

    give_up = GIVE_UP if give_up is None else give_up

    if pix_fmt == "auto":
        pix_fmt = auto_pix_fmt(resolution)
    fps = 1.0 / float(getattr(env, "control_dt", 0.05))
    feats = kitchen_features(resolution, fps=fps, pix_fmt=pix_fmt)
    opened = {t: open_dataset(Path(out) / t, env, feats, fps, crf, preset, encoders, episodes, dataset_format)
              for t in tasks}
    writers = {t: o[0] for t, o in opened.items()}
    paths = {t: o[1] for t, o in opened.items()}
    next_batch = max(o[2] for o in opened.values())   # the batch counter the tasks share
    worlds = {t: o[3] for t, o in opened.items()}
    kitchen = opened[tasks[0]][4]
    start = {t: w.num_episodes for t, w in writers.items()}
    have = sum(min(v, episodes) for v in start.values())
    bar = _progress(episodes * len(tasks), have, f"{len(tasks)} tasks, mixed") if progress else None
    base = jax.random.fold_in(jax.random.PRNGKey(seed), MIXED_STREAM)
    index = {t: i for i, t in enumerate(tasks)}
    timing, batches, t0 = {"sim_s": 0.0, "record_s": 0.0}, 0, time.time()
    failed = dict.fromkeys(tasks, 0)   # each task's episodes in a row that kept none
    try:
        while (max_batches is None or batches < max_batches) and not (stop is not None and stop.is_set()):
            need = {t: episodes - w.num_episodes for t, w in writers.items() if w.num_episodes < episodes}
            if not need:
                break
            n = int(env.num_worlds)
            assigned = world_tasks(list(need), n)
            reset_key, act_key = jax.random.split(jax.random.fold_in(base, next_batch))
            state = env.reset(reset_key, task_ids=jnp.asarray([index[t] for t in assigned], jnp.int32))
            slots = Refill(index, stop) if refill else None
            steps = Refill.limit(env.horizon, need, n) if refill else env.horizon
            begun = {}
            kept = record_batch(env, act, state, act_key, assigned, {t: writers[t] for t in need}, need,
                                next_batch, seed, on_commit=bar.update if bar else None,
                                on_step=_step_hook(bar, next_batch, steps), patience=patience,
                                timing=timing, encode_pool=encode_pool, device_planes=device_planes,
                                refill=slots, begun_out=begun)
            for t in need:
                worlds[t] += begun.get(t, 0)
            next_batch += 1
            batches += 1
            for t, w in writers.items():   # every task's counter moves on: no batch number is used twice
                save_progress(paths[t], next_batch, worlds[t], w, kitchen)
            if bar:
                done = sum(w.num_episodes >= episodes for w in writers.values())
                bar.write(f"mixed batch {next_batch - 1}: kept {sum(kept.values())}/{sum(begun.values())} over "
                          f"{len(need)} tasks; {done}/{len(tasks)} tasks done", file=sys.stderr)
            for t in need:
                failed[t] = 0 if kept.get(t) else failed[t] + begun.get(t, 0)
                check_give_up(t, failed[t], give_up, worlds[t])
    finally:
        if bar:
            bar.close()
    seconds = time.time() - t0
    summaries = []
    for t, w in writers.items():
        if w.num_episodes:
            w.finalize()
        new = w.num_episodes - start[t]
        summaries.append({"task": t, "episodes": w.num_episodes, "new_episodes": new, "worlds": worlds[t],
                          "seconds": round(seconds, 2), "episodes_per_min": round(60.0 * new / max(seconds, 1e-9), 2)})
    return summaries, {k: round(v, 2) for k, v in timing.items()}

