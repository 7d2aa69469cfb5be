"""Recording scripted-expert rollouts of a batch of worlds into LeRobot datasets (used by envs.collect).

:func:`rollout_batch` resets one task's env and records its batch; :func:`record_batch` records an already reset
batch whose worlds may belong to several tasks (a mixed env, ``envs.collect --mixed``), each into its task's
dataset. Per control step a world's recorder gets both camera images (uint8, or YUV planes converted on the
device), the 16-D state, the 12-D action, reward / done; a world's episode is committed at the step after which
``metrics["success"]`` first holds, or dropped at ``done`` / the horizon / by ``patience``.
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
        timing: if given, ``timing["sim_s"]`` / ``["record_s"]`` grow by the seconds spent in the expert and
            env calls with their results' transfer to the host, and in recording (video encoding, commits).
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
                 encode_pool=None, device_planes: bool = False) -> dict[str, int]:
    """Step the reset ``state`` to the horizon, recording world i into ``writers[world_tasks[i]]``; commits up to
    ``max_keep[task]`` successes per task. ``patience`` applies per task (a task's stragglers are dropped once at
    most a quarter of its worlds runs and the step exceeds patience x its longest kept episode); the other
    arguments are :func:`rollout_batch`'s. Returns {task: episodes committed}."""
    import jax

    cams = [video_key(c) for c in DEFAULT_CAMERAS]
    first = writers[world_tasks[0]]
    to_planes = _planes_fn(first.features[cams[0]]["info"]["video.pix_fmt"]) if device_planes else None
    paraphrases = load_paraphrases()
    n = len(world_tasks)
    env_texts = list(env.instruction(state))
    recs = [writers[tk].recorder() for tk in world_tasks]
    task_of = np.asarray(world_tasks)
    active = np.ones(n, bool)
    kept, longest = dict.fromkeys(writers, 0), dict.fromkeys(writers, 0)
    try:
        for t in range(int(env.horizon)):
            t_sim = time.perf_counter()
            action = act(state, jax.random.fold_in(act_key, t))
            if to_planes is None:
                images = np.asarray(state.obs["images"])
            else:
                planes, thumbs = (np.asarray(x) for x in to_planes(state.obs["images"]))
            vec = np.asarray(state.obs["state"], np.float32)
            action_np = np.asarray(action, np.float32)
            state = env.step(state, action)
            success = np.asarray(state.metrics["success"]).astype(bool)
            done = np.asarray(state.done).astype(bool)
            reward = np.asarray(state.reward, np.float32)
            t_rec = time.perf_counter()
            running = np.flatnonzero(active)

            def add(i):
                if to_planes is None:
                    frames = {cams[0]: images[i, 0], cams[1]: images[i, 1]}
                else:
                    frames = {c: Planes(planes[i, j], thumbs[i, j]) for j, c in enumerate(cams)}
                recs[i].add({**frames, STATE_KEY: vec[i], ACTION_KEY: action_np[i], "next.reward": reward[i],
                             "next.done": bool(done[i] or success[i])})
            if encode_pool is None:
                for i in running:
                    add(i)
            else:
                list(encode_pool.map(add, running))
            for i in running:
                tk = world_tasks[i]
                if success[i] and kept[tk] < max_keep[tk]:
                    rng = np.random.default_rng([seed, batch, i])
                    phrase_id, text = paraphrases[tk].instruction(rng, "train", env_texts[i])
                    writers[tk].commit(recs[i], text, {"task_name": tk, "batch": batch, "world": int(i),
                                                       "seed": seed, "paraphrase_index": phrase_id,
                                                       "env_instruction": env_texts[i]})
                    kept[tk] += 1
                    longest[tk] = max(longest[tk], t + 1)
                    active[i] = False
                    if on_commit:
                        on_commit()
                elif success[i] or done[i]:
                    recs[i].discard()
                    active[i] = False
            for tk in writers:  # a task's quota met, or its last quarter running long past its longest kept episode
                mine = task_of == tk
                if kept[tk] >= max_keep[tk] or (patience and kept[tk] and (active & mine).sum() * 4 <= mine.sum()
                                                and t + 1 > patience * longest[tk]):
                    for i in np.flatnonzero(active & mine):
                        recs[i].discard()
                    active &= ~mine
            if timing is not None:
                timing["sim_s"] = timing.get("sim_s", 0.0) + t_rec - t_sim
                timing["record_s"] = timing.get("record_s", 0.0) + time.perf_counter() - t_rec
            if on_step:
                on_step(t, int(active.sum()))
            if not active.any():
                break
    finally:
        for i in np.flatnonzero(active):
            recs[i].discard()
    return kept
