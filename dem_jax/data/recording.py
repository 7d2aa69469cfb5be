"""Recording scripted-expert rollouts of a reset batch of worlds into LeRobot datasets (used by dem_jax.data.collect).

:func:`record_batch` steps a reset batch whose worlds may belong to several tasks (a mixed env) and records each
world into its task's dataset. Per control step a world's recorder gets both camera images (uint8 [H, W, 3]), the
16-D state, the 12-D action, reward / done; a world's episode is committed at the step after which
``metrics["success"]`` first holds, or dropped at ``done`` / the horizon / by ``patience``. The loop is pipelined:
once step t's results are on the host, the expert call and env step t + 1 are dispatched (with their inputs'
transfers to the host started), so the device computes while the host records step t (same calls, keys, files).
"""
from __future__ import annotations

import time

import numpy as np

from dem_jax.data.kitchen_demos import DEFAULT_CAMERAS, video_key
from dem_jax.data.lerobot import ACTION_KEY, STATE_KEY
from envs.paraphrases import load_paraphrases


def record_batch(env, act, state, act_key, world_tasks: list[str], writers: dict, max_keep: dict, batch: int,
                 seed: int, on_commit=None, on_step=None, patience: float = 2.0, timing: dict | None = None,
                 encode_pool=None) -> dict[str, int]:
    """Step the reset ``state`` to the horizon, recording world i into ``writers[world_tasks[i]]``.

    Args:
        env: the `envs` contract (docs/interfaces.md): ``step(state, action)``, ``horizon``, ``instruction(state)``;
            ``state.obs["images"]`` uint8 [N, 2, H, W, 3], ``state.obs["state"]`` float [N, 16].
        act: ``act(state, key) -> action [N, 12]`` (the expert, jitted by the caller), or ``-> (recorded,
            executed)``: the action stored and the one stepped (:func:`dem_jax.data.collect.perturbed`); step t uses
            ``fold_in(act_key, t)``.
        world_tasks: each world's task (N names); writers: {task: DatasetWriter}.
        max_keep: {task: episodes to commit at most} (successes beyond it are dropped).
        batch, seed: the batch number and collection seed, stored with each episode and seeding its paraphrase.
        on_commit() / on_step(t, active): progress hooks.
        patience: per task, once at most a quarter of its episodes still runs and the step exceeds ``patience`` x
            its longest kept episode, its stragglers are dropped (they mostly fail at the horizon); 0: never.
        timing: if given, ``timing["sim_s"]`` / ``["record_s"]`` grow by the seconds the host waits for the expert
            and env calls and their results' transfer, and spends recording (video encoding, commits).
        encode_pool: an executor that records the worlds' frames of a step in parallel (each world has its own
            encoders, so its frames stay in order; PyAV releases the GIL while encoding); None: one after another.
            Commits stay in world order on the calling thread either way (the same files).
    Returns {task: episodes committed}.
    """
    import jax

    cams = [video_key(c) for c in DEFAULT_CAMERAS]
    paraphrases = load_paraphrases()
    n = len(world_tasks)
    env_texts = list(env.instruction(state))
    recs = [writers[tk].recorder() for tk in world_tasks]
    task_of = np.asarray(world_tasks)
    mine = {tk: task_of == tk for tk in writers}
    started = {tk: int(m.sum()) for tk, m in mine.items()}
    active = np.ones(n, bool)
    unfinished = np.ones(n, bool)  # recorders neither committed nor discarded yet
    kept, longest = dict.fromkeys(writers, 0), dict.fromkeys(writers, 0)
    horizon = int(env.horizon)

    def dispatch(s, t):  # step t's inputs' transfers to the host and the step itself, all asynchronous
        action = act(s, jax.random.fold_in(act_key, t))
        action, executed = action if isinstance(action, tuple) else (action, action)
        inputs = (s.obs["images"], s.obs["state"], action)
        for x in inputs:
            if hasattr(x, "copy_to_host_async"):  # a jax array (a test's env may hand numpy arrays)
                x.copy_to_host_async()
        return inputs, env.step(s, executed)

    t_sim = time.perf_counter()
    inputs, nxt = dispatch(state, 0)
    try:
        for t in range(horizon):
            images, vec, action_np = (np.asarray(x) for x in inputs)
            vec, action_np = vec.astype(np.float32, copy=False), action_np.astype(np.float32, copy=False)
            success = np.asarray(nxt.metrics["success"]).astype(bool)
            done = np.asarray(nxt.done).astype(bool)
            reward = np.asarray(nxt.reward, np.float32)
            running = np.flatnonzero(active)
            ends = []  # this step's (world, kept?) in world order, applied after its frames are recorded
            for i in running:
                tk = world_tasks[i]
                if success[i] and kept[tk] < max_keep[tk]:
                    ends.append((i, True))
                    kept[tk] += 1
                    longest[tk] = max(longest[tk], t + 1)
                    active[i] = False
                elif success[i] or done[i]:
                    ends.append((i, False))
                    active[i] = False
            dropped = []
            for tk, m in mine.items():  # a task's quota met, or its last quarter running long past its longest kept
                if kept[tk] >= max_keep[tk]:
                    late = active & m
                elif patience and kept[tk] and (active & m).sum() * 4 <= started[tk] and t + 1 > patience * longest[tk]:
                    late = active & m
                else:
                    continue
                dropped += np.flatnonzero(late).tolist()
                active &= ~late
            if active.any() and t + 1 < horizon:
                inputs, nxt = dispatch(nxt, t + 1)
            t_rec = time.perf_counter()

            def add(i):
                recs[i].add({cams[0]: images[i, 0], cams[1]: images[i, 1], STATE_KEY: vec[i],
                             ACTION_KEY: action_np[i], "next.reward": reward[i],
                             "next.done": bool(done[i] or success[i])})
            if encode_pool is None:
                for i in running:
                    add(i)
            else:
                list(encode_pool.map(add, running))
            for i, keep in ends:
                tk = world_tasks[i]
                if keep:
                    rng = np.random.default_rng([seed, batch, i])
                    phrase_id, text = paraphrases[tk].instruction(rng, "train", env_texts[i])
                    writers[tk].commit(recs[i], text, {"task_name": tk, "batch": batch, "world": int(i), "seed": seed,
                                                       "paraphrase_index": phrase_id,
                                                       "env_instruction": env_texts[i]})
                    if on_commit:
                        on_commit()
                else:
                    recs[i].discard()
                unfinished[i] = False
            for i in dropped:
                recs[i].discard()
                unfinished[i] = False
            t_end = time.perf_counter()
            if timing is not None:
                timing["sim_s"] = timing.get("sim_s", 0.0) + t_rec - t_sim
                timing["record_s"] = timing.get("record_s", 0.0) + t_end - t_rec
            t_sim = t_end
            if on_step:
                on_step(t, int(active.sum()))
            if not active.any():
                break
    finally:
        for i in np.flatnonzero(unfinished):
            recs[i].discard()
    return kept
