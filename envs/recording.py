"""Recording scripted-expert rollouts of a batch of worlds into LeRobot datasets (used by envs.collect).

:func:`rollout_batch` resets one task's env and records its batch; :func:`record_batch` records an already reset
batch whose worlds may belong to several tasks (a mixed env, ``envs.collect --mixed``), each into its task's
dataset. Per control step a world's recorder gets both camera images (uint8, or YUV planes converted on the
device), the 16-D state, the 12-D action, reward / done; a world's episode is committed at the step after which
``metrics["success"]`` first holds, or dropped at ``done`` / the horizon / by ``patience``. The loop is pipelined:
once step t's results are on the host, the expert call and env step t + 1 are dispatched (with their inputs'
transfers to the host started), so the device computes while the host records step t (same calls, keys, files).
"""
from __future__ import annotations

import functools
import time

import numpy as np

from dem_jax.data.kitchen_demos import DEFAULT_CAMERAS, video_key
from dem_jax.data.lerobot import ACTION_KEY, STATE_KEY
from dem_jax.data.video import Planes, rgb_to_planes
from dem_jax.data.writer import DatasetWriter
from envs.paraphrases import load_paraphrases
from envs.refill import REFILL_STREAM, Refill


@functools.lru_cache(maxsize=None)
def _planes_fn(pix_fmt: str):
    """Jitted: uint8 RGB images [N, 2, H, W, 3] -> (the encoders' planes [N, 2, ...], RGB thumbnails [::4, ::4]),
    computed where the images are (the GPU), so the host gets 1.5 bytes per pixel for yuv420p instead of 3 and
    runs no libswscale conversion per frame (dem_jax.data.video.rgb_to_planes)."""
    import jax
    return jax.jit(lambda images: (rgb_to_planes(images, pix_fmt), images[:, :, ::4, ::4]))


def rollout_batch(env, act, rng_key, writer: DatasetWriter, task: str, batch: int, seed: int,
                  max_keep: int, on_commit=None, on_step=None,
                  patience: float = 2.0, timing: dict | None = None, encode_pool=None,
                  device_planes: bool = False) -> tuple[int, int]:
    """Roll out one batch of ``env.num_worlds``-style worlds; commit up to ``max_keep`` successes.

    Args:
        env: object with ``reset(key)``, ``step(state, action)``, ``horizon``, ``instruction(state)``.
        act: ``act(state, key) -> action [N, 12]`` (the expert, jitted by the caller).
        rng_key: jax PRNG key of this batch. on_commit() / on_step(t, active): progress hooks.
        patience: once at most a quarter of the worlds is still running and the step exceeds
            ``patience`` x the longest episode kept in this batch, the stragglers are dropped
            (they would mostly fail at the horizon); 0 runs every world to the horizon.
        timing: if given, ``timing["sim_s"]`` / ``["record_s"]`` grow by the seconds the host waits for the
            expert and env calls and their results' transfer (what the recording did not hide), and spends in
            recording (video encoding, commits).
        encode_pool: an executor (``concurrent.futures``) that records the worlds' frames of a step in parallel
            (each world has its own encoders, so its frames stay in order; PyAV releases the GIL while encoding);
            None: one world after another. Commits stay in world order on the calling thread either way.
        device_planes: convert the frames to the encoders' YUV planes where the env's images are (jax,
            dem_jax.data.video.rgb_to_planes; within 1 of libswscale's values) and hand the recorders those: the
            host gets 1.5 bytes per pixel instead of 3 and runs no conversion per frame. Off by default: on a CPU
            it is slower (XLA's conversion competes with the encoders), and it is not yet timed on a GPU host.
    Returns (worlds rolled out, episodes committed).
    """
    import jax

    reset_key, act_key = jax.random.split(rng_key)
    state = env.reset(reset_key)
    n = int(np.asarray(state.obs["state"]).shape[0])
    kept = record_batch(env, act, state, act_key, [task] * n, {task: writer}, {task: max_keep}, batch, seed,
                        on_commit, on_step, patience, timing, encode_pool, device_planes)
    return n, kept[task]


def record_batch(env, act, state, act_key, world_tasks: list[str], writers: dict, max_keep: dict, batch: int,
                 seed: int, on_commit=None, on_step=None, patience: float = 2.0, timing: dict | None = None,
                 encode_pool=None, device_planes: bool = False, refill: Refill | None = None,
                 begun_out: dict | None = None) -> dict[str, int]:
    """Step the reset ``state`` to the horizon, recording world i into ``writers[world_tasks[i]]``; commits up to
    ``max_keep[task]`` successes per task. ``patience`` applies per task (a task's stragglers are dropped once at
    most a quarter of its episodes runs and the step exceeds patience x its longest kept episode); the other
    arguments are :func:`rollout_batch`'s. ``refill`` (envs.refill): a finished world starts its next episode
    in place, for the task then most short, until every quota is met (the env needs ``step_refill``).
    ``begun_out``, if given, grows by each task's episodes begun (worlds rolled out). Returns {task: episodes
    committed}."""
    import jax

    cams = [video_key(c) for c in DEFAULT_CAMERAS]
    first = writers[world_tasks[0]]
    to_planes = _planes_fn(first.features[cams[0]]["info"]["video.pix_fmt"]) if device_planes else None
    paraphrases = load_paraphrases()
    n = len(world_tasks)
    world_tasks = list(world_tasks)   # a refilled world may change task
    env_texts = list(env.instruction(state))
    recs = [writers[tk].recorder() for tk in world_tasks]
    task_of = np.asarray(world_tasks)
    mine = {tk: task_of == tk for tk in writers}   # each task's worlds (a refill moves a world between them)
    active = np.ones(n, bool)
    unfinished = np.ones(n, bool)  # recorders neither committed nor discarded yet
    kept, longest = dict.fromkeys(writers, 0), dict.fromkeys(writers, 0)
    horizon = int(env.horizon)
    # Per world: its episode in this batch (0: the first), the step its episode began; per task: episodes begun.
    # With a refill, `pending` worlds were reset by the last dispatch and record from the next step on.
    episode, begun, started = np.zeros(n, int), np.zeros(n, int), {tk: world_tasks.count(tk) for tk in writers}
    pending, layout_seed = np.zeros(n, bool), np.zeros(n, np.int64)
    limit = refill.limit(horizon, max_keep, n) if refill else horizon
    plan = None   # the refill of the next dispatch: (mask, task ids, layout seeds), numpy [N]
    seeds_rng = np.random.default_rng([seed, batch, REFILL_STREAM])

    def shortfall():  # {task: episodes still needed beyond those kept and those running or about to}
        busy = active | pending
        return {tk: max_keep[tk] - kept[tk] - int((busy & m).sum()) for tk, m in mine.items()}

    def dispatch(s, t):  # step t's inputs' transfers to the host and the step itself, all asynchronous
        frames = (s.obs["images"],) if to_planes is None else to_planes(s.obs["images"])
        action = act(s, jax.random.fold_in(act_key, t))
        inputs = (*frames, s.obs["state"], action)
        for x in inputs:
            if hasattr(x, "copy_to_host_async"):  # a jax array (a test's env may hand numpy arrays)
                x.copy_to_host_async()
        if refill is None:
            return inputs, env.step(s, action)
        return inputs, env.step_refill(s, action, *(plan or (np.zeros(n, bool), np.zeros(n, np.int32),
                                                                 np.zeros(n, np.int32))))

    def on_host(inputs):  # -> (frames of world i: a callable, state vectors, actions), waiting for the transfers
        *frames, vec, action = (np.asarray(x) for x in inputs)
        vec, action = vec.astype(np.float32, copy=False), action.astype(np.float32, copy=False)
        if to_planes is None:
            return lambda i: {cams[0]: frames[0][i, 0], cams[1]: frames[0][i, 1]}, vec, action
        return lambda i: {c: Planes(frames[0][i, j], frames[1][i, j]) for j, c in enumerate(cams)}, vec, action

    # Pipelined: once step t's results are on the host, step t + 1 is dispatched, and the device computes it
    # while the host records step t (the same calls, keys and files as one step after another).
    t_sim = time.perf_counter()
    inputs, nxt = dispatch(state, 0)
    try:
        for t in range(limit):
            frames, vec, action_np = on_host(inputs)
            success = np.asarray(nxt.metrics["success"]).astype(bool)
            done = np.asarray(nxt.done).astype(bool)
            reward = np.asarray(nxt.reward, np.float32)
            running = np.flatnonzero(active)
            ends = []  # this step's (world, kept?, task, episode, layout seed) in world order, applied after its
            #            frames are recorded (a refill below may give the world its next episode first)
            for i in running:
                tk = world_tasks[i]
                if success[i] and kept[tk] < max_keep[tk]:
                    ends.append((i, True, tk, int(episode[i]), int(layout_seed[i])))
                    kept[tk] += 1
                    longest[tk] = max(longest[tk], t + 1 - begun[i])
                    active[i] = False
                elif success[i] or done[i]:
                    ends.append((i, False, tk, 0, 0))
                    active[i] = False
            short = shortfall() if refill is not None else None
            dropped = []
            for tk, m in mine.items():  # a task's quota met, or its last quarter running long past its longest kept
                if kept[tk] >= max_keep[tk]:
                    pending &= ~m   # reset for a task no longer short: idle until refilled
                    late = active & m
                elif (patience and kept[tk] and (active & m).sum() * 4 <= started[tk]
                      and (refill is None or short[tk] <= 0 or refill.stopped())):
                    late = active & m & (t + 1 - begun > patience * longest[tk])
                else:
                    continue
                dropped += np.flatnonzero(late).tolist()
                active &= ~late
            plan = None
            if refill is not None and t + 2 < limit:   # idle worlds start the episodes still short
                new = refill.assign(np.flatnonzero(~(active | pending)), n, shortfall(), seeds_rng)
                if new:
                    plan = (np.zeros(n, bool), np.zeros(n, np.int32), np.zeros(n, np.int32))
                    for i, tk, layout in new:
                        plan[0][i], plan[1][i], plan[2][i] = True, refill.task_index[tk], layout
                        mine[world_tasks[i]][i], mine[tk][i] = False, True
                        world_tasks[i], layout_seed[i] = tk, layout
                        episode[i] += 1
                        started[tk] += 1
            arrived = np.flatnonzero(pending)   # reset in `nxt`: recorded from step t + 1 on
            if len(arrived):
                texts = env.instruction(nxt)
                for i in arrived:
                    env_texts[i], recs[i], begun[i] = texts[i], writers[world_tasks[i]].recorder(), t + 1
                    unfinished[i] = True
            pending[:] = False
            if plan is not None:
                pending |= plan[0]
            if (active.any() or len(arrived) or plan is not None) and t + 1 < limit:
                inputs, nxt = dispatch(nxt, t + 1)
            t_rec = time.perf_counter()

            def add(i):
                recs[i].add({**frames(i), STATE_KEY: vec[i], ACTION_KEY: action_np[i], "next.reward": reward[i],
                             "next.done": bool(done[i] or success[i])})
            if encode_pool is None:
                for i in running:
                    add(i)
            else:
                list(encode_pool.map(add, running))
            for i, keep, tk, r, layout in ends:
                if keep:
                    rng = np.random.default_rng([seed, batch, i] + ([r] if r else []))
                    phrase_id, text = paraphrases[tk].instruction(rng, "train", env_texts[i])
                    meta = {"task_name": tk, "batch": batch, "world": int(i), "seed": seed,
                            "paraphrase_index": phrase_id, "env_instruction": env_texts[i]}
                    if r:   # a refilled world's later episode: its number in the world and its layout seed
                        meta.update(refill=r, layout_seed=layout)
                    writers[tk].commit(recs[i], text, meta)
                    if on_commit:
                        on_commit()
                else:
                    recs[i].discard()
                unfinished[i] = False
            for i in dropped:
                recs[i].discard()
                unfinished[i] = False
            active[arrived] = True
            t_end = time.perf_counter()
            if timing is not None:
                timing["sim_s"] = timing.get("sim_s", 0.0) + t_rec - t_sim
                timing["record_s"] = timing.get("record_s", 0.0) + t_end - t_rec
            t_sim = t_end
            if on_step:
                on_step(t, int(active.sum()))
            if not (active.any() or pending.any()):
                break
    finally:
        for i in np.flatnonzero(unfinished):
            recs[i].discard()
        if begun_out is not None:
            for tk, k in started.items():
                begun_out[tk] = begun_out.get(tk, 0) + k
    return kept
