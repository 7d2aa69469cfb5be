"""``evaluate(policy, tasks, episodes, ...) -> results``: every task's episodes as compiled batched rollouts.

``N = min(num_envs, episodes)`` worlds are built once (``envs.make``, layout seeds from the evaluation range of
:mod:`dem_jax.evaluation.seeds`), and each task runs ``ceil(episodes / N)`` batches through one compiled
:class:`~dem_jax.evaluation.rollout.Rollout` (only the first ``episodes`` worlds count). Each
world's instruction is a held-out *evaluation* paraphrase (``envs/paraphrases.py``, split ``"eval"``) with
the slot of the env's templated instruction filled in; language tokens are computed once per batch before
the rollout. Envs and compiled rollouts live in an :class:`EvalCache`, so repeated evaluations (training
hook) compile nothing new and keep memory flat.

Several tasks run one at a time through ONE env of all of them (``envs.make(list_of_tasks)``: the kitchen model
is shared, each world runs its own task's init / success / horizon) with ``N`` worlds, every batch reset with all
its worlds on the task at hand (``env.reset(key, task_ids)``), so the reset, the rollout's programs and the policy
call are compiled once for all tasks instead of once per task. The seeds, layouts, instructions and expert noise
are those of the task's own env; a single task runs through its own env. The first task's ``compile_s`` holds the
rollout's compile, the others' are 0 (the reset compiles at the first reset, inside the first task's ``setup_s``).
This is the only execution mode since 2026-12-24 (docs/evaluation.md, "Execution mode": a program per task, with or
without compiles in threads, and all tasks in one mixed batch measured no gain and were removed).
On a 2-core CPU (2 worlds, 32^2) the 16-task env's reset compiled in 26 + 78 s (lower + XLA) against OpenDrawer's
20 + 50 s alone, and its step in 18 + 53 s against 19 + 61 s.
"""
from __future__ import annotations

import math
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.argtypes import task_names
from dem_jax.evaluation import report
from dem_jax.evaluation.policies import REFERENCE_POLICIES, PolicyFn, reference_policy
from dem_jax.evaluation.policy_program import PolicyPrograms
from dem_jax.evaluation.progress import Progress
from dem_jax.evaluation.rollout import Rollout
from dem_jax.evaluation.seeds import EVAL_SEED_OFFSET


class EvalCache:
    """Envs keyed by (task or tuple of tasks, N worlds, S px, seed_offset, render) and compiled rollouts keyed by
    env + policy + options."""

    def __init__(self):
        self.envs: dict[tuple, Any] = {}
        self.rollouts: dict[tuple, Rollout] = {}
        self._policies: dict[tuple, PolicyFn] = {}
        self.policy_programs = PolicyPrograms()  # obs-only policies' compiled calls, shared by the rollouts

    def env(self, task: str, num_worlds: int, resolution: int, seed_offset: int, render: bool):
        """The cached env; a render-free request reuses a rendering env of the same key if one exists."""
        key = (task, num_worlds, resolution, seed_offset, render)
        if not render and key not in self.envs and key[:-1] + (True,) in self.envs:
            return self.envs[key[:-1] + (True,)]
        if key not in self.envs:
            import envs
            self.envs[key] = envs.make(task, num_worlds=num_worlds, resolution=resolution, render=render,
                                       seed_offset=seed_offset)
        return self.envs[key]

    def policy(self, policy: str | PolicyFn, env_key: tuple, env) -> PolicyFn:
        if isinstance(policy, PolicyFn):
            return policy
        key = (policy,) + env_key
        if key not in self._policies:
            self._policies[key] = reference_policy(policy, env)
        return self._policies[key]

    def rollout(self, env_key: tuple, env, policy: PolicyFn, **options) -> Rollout:
        key = env_key + (id(policy), tuple(sorted(options.items())))
        if key not in self.rollouts:
            self.rollouts[key] = Rollout(env, policy, programs=self.policy_programs, **options)
        return self.rollouts[key]


def eval_instructions(task: str, templated: Sequence[str], seed: int, batch: int) -> list[str]:
    """One held-out paraphrase per world (deterministic in seed, task, batch and world index)."""
    from envs.paraphrases import load_paraphrases
    table = load_paraphrases()
    if task not in table:
        raise KeyError(f"no paraphrases for task {task!r}")
    tp = table[task]
    tid = zlib.crc32(task.encode())
    return [tp.instruction(np.random.default_rng([seed, tid, batch, i]), "eval", text)[1]
            for i, text in enumerate(templated)]


def instruction_slots(task: str, templated: Sequence[str]) -> list[str | None]:
    """Each world's slot value (the drawer's fixture, the burner, the rack's direction, ...), read from the env's
    templated instruction; None for a task without a slot. The report breaks success down by it."""
    from envs.paraphrases import load_paraphrases
    tp = load_paraphrases()[task]
    return [tp.extract_slot(text) for text in templated]


def kitchen_fingerprint() -> str:
    """The kitchen model the envs run (``envs.kitchen_mjcf.Kitchen.fingerprint``): results from another one are not
    comparable (the scene differs), so the report records it and ``evaluate.py`` reuses no result across it."""
    from envs import kitchen_mjcf
    return kitchen_mjcf.build().fingerprint


def evaluate(policy: str | PolicyFn, tasks: str | Sequence[str] = "all", episodes: int = 100,
             num_envs: int = 256, resolution: int = 256, replan: int | None = None,
             max_steps: int | None = None, seed: int = 0, seed_offset: int = EVAL_SEED_OFFSET,
             params: Any = None, video_dir: str | Path | None = None, video_episodes: int = 0,
             time_policy: bool = True, cache: EvalCache | None = None,
             log: Callable[[str], None] | None = print, done: Mapping[str, dict] | None = None,
             on_task: Callable[[str, dict], None] | None = None, progress: bool = False,
             compile_only: bool = False) -> dict:
    """Closed-loop success of ``policy`` on ``tasks`` (see module docstring).

    Args:
      policy: a :class:`PolicyFn` or a reference policy name (``expert | random | zero``).
      tasks: ``"all"`` (every implemented task), a comma-separated string or a sequence of task names; with more
        than one, they share one env and its compiled programs (module docstring).
      episodes / num_envs: episodes per task; worlds per batch (``N = min(num_envs, episodes)``).
      resolution: camera resolution S (S x S px).
      params: the policy's params (default ``policy.params``); an argument of the compiled program.
      replan: actions executed per policy call (default: the policy's; forced to 1 for H = 1).
      max_steps: a cap on control steps per episode (default: none); each task still stops at its own horizon
        (a cap above the env's horizon, the longest evaluated task's, is that horizon).
      seed / seed_offset: PRNG seed of resets (batch b: ``PRNGKey(seed + 2b)``), policy noise
        (``PRNGKey(seed + 2b + 1)``) and instructions / the layout seed range (default: evaluation).
      video_dir, video_episodes: write MP4s of the first ``video_episodes`` episodes of every task.
      time_policy: measure policy-call latency (``Rollout``'s ``time_policy``).
      cache: the :class:`EvalCache` to build envs and compile rollouts in (default: a new one).
      log: where the per-task result lines go (None: nowhere).
      done: entries of tasks already evaluated with these settings (``evaluate.py``'s partial results):
        those tasks are not run again and their entries are used as they are.
      on_task: called as ``on_task(task, entry)`` once each task's entry is final (to save it).
      progress: a tqdm bar (stderr) over all episodes, updated per batch, naming the task and whether it is
        compiling or rolling out; ``log`` lines are then written above it.
      compile_only: set up and compile the programs this evaluation runs (into JAX's persistent compilation
        cache, where one is set: a later evaluation with the same settings loads them) and roll nothing out.
        Returns ``{"policy", "config", "compiled": {task: {setup_s, compile_s, policy_compile_s, replan}},
        "totals": {"compile_s", "elapsed_s"}}``; only the first task is set up (its programs are every task's);
        ``done`` is ignored and ``on_task`` never called.
    Returns a JSON-able dict: ``policy``, ``config`` (``shared_programs``: whether several tasks shared one env),
    ``tasks`` (per task: successes, episodes, rate, stderr, mean_length, policy_ms_median/mean, setup_s (s: the env
    build, batch 0's reset + instructions, with their compiles), compile_s (s; ``policy_compile_s`` of it), wall_s
    (s), steps_per_s, per-episode seeds, instructions, success, length, its videos), ``categories``, ``average``,
    ``totals`` (``done`` tasks' times included, except in ``elapsed_s``), ``videos``.
    """
    import envs
    if isinstance(policy, str) and policy not in REFERENCE_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected a PolicyFn or one of {REFERENCE_POLICIES}")
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes={episodes} and num_envs={num_envs} must be >= 1")
    if video_episodes and video_dir is None:
        raise ValueError("video_episodes > 0 needs video_dir")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps={max_steps} must be >= 1 (or None: each task's horizon)")
    names = task_names(tasks, envs.TASKS)
    cache = cache if cache is not None else EvalCache()
    n = min(num_envs, episodes)
    batches = math.ceil(episodes / n)
    k_video = min(video_episodes, n)
    needs_images = policy.needs_images if isinstance(policy, PolicyFn) else False
    render = needs_images or k_video > 0
    label = policy.name if isinstance(policy, PolicyFn) else policy
    per_task, t_all = {}, time.perf_counter()

    # the params every compiled program gets: through PolicyFn.prepare once per evaluation
    prepared = policy.program_params(params) if isinstance(policy, PolicyFn) else params
    done = {t: dict(done[t]) for t in names if t in (done or {}) and not compile_only}
    todo = [t for t in names if t not in done]
    bar = Progress(len(names) * episodes, len(done) * episodes, log, enabled=progress)
    log = bar.write
    group = tuple(names) if len(todo) > 1 else None  # the env all tasks share (None: a task's own env)
    if compile_only and group:
        todo = todo[:1]  # the first task compiles the programs every task shares

    def batch_inputs(env, pol, task, b):
        # Batch b: reset key PRNGKey(seed + 2b), rollout key PRNGKey(seed + 2b + 1). Batch 0 thus has the
        # layouts and expert noise of `python -m envs.expert_eval --seed <seed>` (same world count,
        # --seed-offset 0).
        key = jax.random.PRNGKey(seed + 2 * b)
        state0 = env.reset(key, jnp.full((n,), group.index(task), jnp.int32)) if group else env.reset(key)
        templated = env.instruction(state0)
        instr = eval_instructions(task, templated, seed, b)
        lang = pol.encode(instr) if pol.encode is not None else {}
        return state0, (instr, instruction_slots(task, templated)), lang, jax.random.PRNGKey(seed + 2 * b + 1)

    try:
        for task in todo:
            bar.phase(task, "building the env")
            t_set = time.perf_counter()
            env_key = (group or task, n, resolution, seed_offset, render)
            env = cache.env(*env_key)
            pol = cache.policy(policy, env_key, env)
            ro = cache.rollout(env_key, env, pol, replan=replan, max_steps=_step_cap(max_steps, env),
                               video_worlds=k_video, time_policy=time_policy)
            p = pol.params if prepared is None else prepared
            succ, length, seeds, texts, slots, lat, wall, steps = [], [], [], [], [], [], 0.0, 0
            task_videos: list[str] = []
            for b in range(batches):
                state0, (instr, slot), lang, k_roll = batch_inputs(env, pol, task, b)
                if b == 0:
                    setup_s = time.perf_counter() - t_set  # env build (once per env), reset, instructions + encoding
                    bar.phase(task, "compiling")
                    fresh = not ro.compiled  # 0 s after the first task (its programs are every task's)
                    compile_s = ro.compile(p, state0, lang, k_roll)
                    compile_s, policy_s = (compile_s, ro.policy_compile_s) if fresh else (0.0, 0.0)
                    if compile_only:
                        break
                bar.phase(task, f"batch {b + 1}/{batches}")
                out = ro(p, state0, lang, k_roll)
                keep = min(n, episodes - b * n)
                bar.update(keep)
                succ += out["success"][:keep].tolist()
                length += out["length"][:keep].tolist()
                seeds += out["seed"][:keep].tolist()
                texts += instr[:keep]
                slots += slot[:keep]
                lat += out["policy_ms"].tolist()
                wall += out["wall_s"]
                steps += out["world_steps"]
                if b == 0 and k_video:
                    from dem_jax.evaluation.video import write_task_videos
                    task_videos = write_task_videos(video_dir, task, out, range(k_video), instr, env.control_dt)
            if compile_only:
                per_task[task] = _compiled_entry(setup_s, compile_s, policy_s, ro)
                continue
            per_task[task] = _task_entry(task, succ, length, seeds, texts, slots, lat, compile_s, wall, steps, n,
                                         batches, ro.replan)
            per_task[task]["videos"] = task_videos
            # of compile_s: the shared policy call's compile (split loop, the first task that needs it)
            per_task[task].update(policy_compile_s=float(policy_s), setup_s=setup_s)
            _log_entry(log, label, task, per_task[task])
            if on_task is not None:
                on_task(task, per_task[task])
    finally:
        bar.close()
    if not compile_only:
        per_task = {t: done[t] if t in done else per_task[t] for t in names}
    config = {"episodes": episodes, "num_envs": n, "resolution": resolution,
              "replan": next(iter(per_task.values()))["replan"], "max_steps": max_steps, "seed": seed,
              "seed_offset": seed_offset, "shared_programs": group is not None, "kitchen": kitchen_fingerprint()}
    compile_total = sum(e["compile_s"] for e in per_task.values())
    if compile_only:
        return {"policy": label, "config": config, "compiled": per_task,
                "totals": {"compile_s": compile_total, "elapsed_s": time.perf_counter() - t_all}}
    videos = [v for e in per_task.values() for v in e.get("videos", [])]
    summary = report.summarize(per_task, envs.CATEGORIES)
    wall = sum(e["wall_s"] for e in per_task.values())
    steps = sum(e["world_steps"] for e in per_task.values())
    totals = {"wall_s": wall, "compile_s": compile_total,
              "world_steps": steps, "steps_per_s": steps / wall if wall > 0 else None,
              "elapsed_s": time.perf_counter() - t_all}
    return {"policy": label, "config": config, "tasks": per_task, **summary, "totals": totals,
            "videos": videos}


def _compiled_entry(setup_s: float, compile_s: float, policy_s: float, ro: Rollout) -> dict:
    """A task's ``evaluate(compile_only=True)`` entry: its set-up and compile seconds (of them the policy call's)."""
    return {"setup_s": setup_s, "compile_s": compile_s, "policy_compile_s": float(policy_s), "replan": ro.replan}


def _step_cap(max_steps: int | None, env) -> int | None:
    """The rollout's ``max_steps`` (control steps): the cap, at most ``env.horizon`` (each world still stops at its
    own task's horizon), or None (the horizon)."""
    return None if max_steps is None else min(max_steps, env.horizon)


def _task_entry(task, succ, length, seeds, texts, slots, lat, compile_s, wall, steps, n, batches, replan) -> dict:
    """A task's results entry: ``report.task_entry`` (with ``by_slot``) + latencies, times, world-steps and
    per-episode lists."""
    import envs
    entry = report.task_entry(task, report.category_of(task, envs.CATEGORIES), succ, length, slots)
    entry.update(policy_ms_median=float(np.median(lat)) if lat else None,
                 policy_ms_mean=float(np.mean(lat)) if lat else None, policy_calls=len(lat),
                 compile_s=compile_s, wall_s=wall, world_steps=steps,
                 steps_per_s=steps / wall if wall > 0 else None, num_worlds=n, batches=batches, replan=replan,
                 episode_seeds=seeds, instructions=texts, episode_slot=slots, episode_success=succ,
                 episode_length=length)
    return entry


def _log_entry(log, label: str, task: str, entry: dict) -> None:
    if log:
        log(f"[eval] {label} {task}: {entry['successes']}/{entry['episodes']} success "
            f"({100 * entry['success_rate']:.1f}%), mean length {entry['mean_length']:.1f}, "
            f"compile {entry['compile_s']:.1f}s, run {entry['wall_s']:.1f}s, "
            f"{entry['steps_per_s'] or 0:.1f} world-steps/s")

