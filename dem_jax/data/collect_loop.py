"""The collector's batch loop and dataset state (used by :mod:`dem_jax.data.collect`).

:func:`collect_env` collects one env's tasks into ``<out>/<Task>`` until each holds ``episodes`` episodes, in
either form: a **mixed** env over several tasks (``env.reset(key, task_ids=...)``; each batch's worlds are split
over the tasks still short, world w doing the w mod T'-th; keys from ``MIXED_STREAM``), or a **per-task** env
of one task (``env.reset(key)``; keys from the task's own stream, ``fold_in(PRNGKey(seed), task_id)``). Each
batch is reset with the first half of ``split(fold_in(base, batch))`` and its expert keyed with the second.
Resumable: every task's ``meta/collect.json`` holds the next batch number (shared by a mixed env's tasks), the
worlds rolled out and the kitchen model's fingerprint; a re-run continues from the committed episodes and never
repeats a batch, and refuses to append to a dataset recorded on another kitchen.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from dem_jax.data.errors import DatasetError
from dem_jax.data.lerobot import atomic_write_text, read_json
from dem_jax.data.recording import record_batch
from dem_jax.data.video import auto_pix_fmt
from dem_jax.data.writer import DatasetWriter, kitchen_features

MIXED_STREAM = 1 << 20   # jax.random.fold_in(PRNGKey(seed), MIXED_STREAM): the mixed batches' keys (task ids < it)
GIVE_UP = 200   # --give-up's default: a task's episodes in a row without one kept (the experts solve >= 99 %)


class GaveUp(RuntimeError):
    """A task rolled out ``give_up`` episodes in a row and kept none (its expert does not solve it here)."""


def dataset_kitchen(root: str | Path) -> str | None:
    """The kitchen fingerprint a collected dataset was recorded on (meta/collect.json), "" when it was collected
    before fingerprints were recorded, None when it was not collected by dem_jax.data.collect."""
    path = Path(root) / "meta" / "collect.json"
    return str(read_json(path).get("kitchen") or "") if path.is_file() else None


def _check_kitchen(state_path: Path, recorded: str | None, kitchen: str | None, have: int, want: int) -> None:
    """Refuses to append episodes to a dataset recorded on another kitchen model; notes a finished stale one."""
    if kitchen is None or have == 0 or recorded == kitchen:
        return
    what = (f"its {have} episodes were recorded on kitchen model {recorded or '(older, not recorded)'}, the "
            f"current kitchen is {kitchen} (envs/kitchen_mjcf.py changed since)")
    if have < want:
        raise DatasetError(state_path, f"{what}: new episodes would not match them; collect into another --out "
                           "directory or delete this dataset", field="kitchen")
    print(f"[collect] note: {state_path.parent.parent}: {what}; it is complete, so nothing is added",
          file=sys.stderr)


def open_dataset(root: Path, env, features: dict, fps: float, crf: int, preset: str, episodes: int,
                 dataset_format: str | None = None) -> tuple[DatasetWriter, Path, int, int, str | None]:
    """A task's dataset at ``root``, opened (resumed) for collecting ``episodes``: (writer, its meta/collect.json,
    the next batch number, the worlds rolled out so far, the env's kitchen fingerprint or None). ``dataset_format``:
    a new dataset's LeRobot format (None: v3.0; an existing one resumes in its own)."""
    writer = DatasetWriter(root, features, fps=fps, crf=crf, preset=preset, dataset_format=dataset_format)
    state_path = root / "meta" / "collect.json"
    saved = read_json(state_path) if state_path.is_file() else {}
    next_batch = max([int(saved.get("next_batch", 0))] +
                     [int(r.get("batch", -1)) + 1 for r in writer.episodes])
    kitchen = getattr(getattr(env, "kit", None), "fingerprint", None)   # None: an env without a kitchen model
    _check_kitchen(state_path, str(saved.get("kitchen") or ""), kitchen, writer.num_episodes, episodes)
    if kitchen is not None and not writer.num_episodes:   # recorded before the first episode (a crash may follow)
        atomic_write_text(state_path, json.dumps({**saved, "kitchen": kitchen}))
    return writer, state_path, next_batch, int(saved.get("worlds", 0)), kitchen


def save_progress(state_path: Path, next_batch: int, worlds: int, writer: DatasetWriter, kitchen: str | None) -> None:
    """After a batch: the writer's staged episodes flushed (v3.0: readers see the finished batches), then
    meta/collect.json: the next batch number, worlds rolled out, episodes, kitchen."""
    writer.flush()
    atomic_write_text(state_path, json.dumps({"next_batch": next_batch, "worlds": worlds,
                                              "episodes": writer.num_episodes, "kitchen": kitchen}))


def check_give_up(task: str, failed: int, give_up: int, worlds: int) -> None:
    """Raise :class:`GaveUp` once ``task``'s last ``failed`` episodes (of ``worlds`` in all) kept none and
    ``failed >= give_up`` (give_up 0: never); the episodes kept before are saved and a re-run resumes."""
    if give_up and failed >= give_up:
        raise GaveUp(f"{task}: none of its last {failed} episodes ({worlds} rolled out in all) succeeded, so its "
                     f"expert does not solve it here; the episodes kept so far are saved (--give-up N sets the "
                     f"limit, 0 never gives up)")


def world_tasks(unfinished: list[str], n: int) -> list[str]:
    """The task of each of ``n`` worlds: world w does ``unfinished[w mod len(unfinished)]``."""
    if not unfinished:
        raise ValueError("world_tasks: no task left")
    return [unfinished[w % len(unfinished)] for w in range(n)]


def _progress(total: int, initial: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit="ep", dynamic_ncols=True, file=sys.stderr)


def collect_env(tasks: list[str], env, act, out: str | Path, episodes: int, resolution: int, *, mixed: bool,
                seed: int = 0, task_id: int = 0, crf: int = 10, pix_fmt: str = "auto", preset: str = "veryfast",
                max_batches: int | None = None, progress: bool = True, patience: float = 2.0,
                stop: threading.Event | None = None, encode_pool=None, give_up: int = GIVE_UP,
                dataset_format: str | None = None) -> list[dict]:
    """Collect ``tasks`` (the env's tasks, in its order) into ``<out>/<task>`` until each holds ``episodes``.

    Args:
        env: a mixed env over ``tasks`` (``mixed=True``) or one task's env (``tasks`` of length 1).
        act: its expert, ``act(state, key) -> [N, 12]`` (jitted by the caller).
        task_id: the per-task form's key stream (the task's index in ``envs.TASKS``); unused when mixed.
        crf / pix_fmt / preset: the videos' H.264 settings (``pix_fmt`` "auto": yuv420p, ``video.auto_pix_fmt``);
        dataset_format: new datasets' LeRobot format (None: v3.0), :func:`open_dataset`'s.
        max_batches: stop after this many batches; ``stop`` (an event set by a timer or signal): after the batch
            in flight. ``patience``, ``encode_pool``: :func:`record_batch`'s; ``give_up``: :func:`check_give_up`'s.
    Returns one summary per task {"task", "episodes", "new_episodes", "worlds", "seconds", "episodes_per_min",
    "sim_s", "record_s"}: ``sim_s`` / ``record_s`` are the env's batches' (shared by a mixed env's tasks).
    """
    import jax
    import jax.numpy as jnp

    if not mixed and len(tasks) != 1:
        raise ValueError(f"collect_env: a per-task env collects one task, got {tasks}")
    if pix_fmt == "auto":
        pix_fmt = auto_pix_fmt(resolution)
    fps = 1.0 / float(getattr(env, "control_dt", 0.05))
    feats = kitchen_features(resolution, fps=fps, pix_fmt=pix_fmt)
    opened = {t: open_dataset(Path(out) / t, env, feats, fps, crf, preset, episodes, dataset_format) for t in tasks}
    writers = {t: o[0] for t, o in opened.items()}
    next_batch = max(o[2] for o in opened.values())   # the batch counter a mixed env's tasks share
    worlds = {t: o[3] for t, o in opened.items()}
    kitchen = opened[tasks[0]][4]
    start = {t: w.num_episodes for t, w in writers.items()}
    bar = (_progress(episodes * len(tasks), sum(min(v, episodes) for v in start.values()),
                     f"{len(tasks)} tasks, mixed" if mixed else tasks[0]) if progress else None)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), MIXED_STREAM if mixed else task_id)
    index = {t: i for i, t in enumerate(tasks)}
    timing, batches, t0 = {"sim_s": 0.0, "record_s": 0.0}, 0, time.time()
    failed = dict.fromkeys(tasks, 0)   # each task's episodes in a row that kept none
    try:
        while (max_batches is None or batches < max_batches) and not (stop is not None and stop.is_set()):
            need = {t: episodes - w.num_episodes for t, w in writers.items() if w.num_episodes < episodes}
            if not need:
                break
            reset_key, act_key = jax.random.split(jax.random.fold_in(base, next_batch))
            if mixed:
                assigned = world_tasks(list(need), int(env.num_worlds))
                state = env.reset(reset_key, task_ids=jnp.asarray([index[t] for t in assigned], jnp.int32))
            else:
                state = env.reset(reset_key)
                assigned = tasks * int(jnp.shape(state.obs["state"])[0])

            def hook(t, active, b=next_batch):
                if bar is not None and t % 25 == 0:
                    bar.set_postfix_str(f"batch {b} step {t}/{env.horizon} active {active}")
            kept = record_batch(env, act, state, act_key, assigned, {t: writers[t] for t in need}, need,
                                next_batch, seed, on_commit=bar.update if bar else None, on_step=hook,
                                patience=patience, timing=timing, encode_pool=encode_pool)
            for t in need:
                worlds[t] += assigned.count(t)
            next_batch += 1
            batches += 1
            for t, w in writers.items():   # every task's counter moves on: no batch number is used twice
                save_progress(opened[t][1], next_batch, worlds[t], w, kitchen)
            if bar:
                done = sum(w.num_episodes >= episodes for w in writers.values())
                bar.write(f"batch {next_batch - 1}: kept {sum(kept.values())}/{len(assigned)} over {len(need)} "
                          f"task(s); {done}/{len(tasks)} tasks done", file=sys.stderr)
            for t in need:
                failed[t] = 0 if kept.get(t) else failed[t] + assigned.count(t)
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
                          "seconds": round(seconds, 2), "episodes_per_min": round(60.0 * new / max(seconds, 1e-9), 2),
                          **{k: round(v, 2) for k, v in timing.items()}})
    return summaries
