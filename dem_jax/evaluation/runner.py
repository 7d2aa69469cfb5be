"""``evaluate(policy, tasks, episodes, ...) -> results``: every task's episodes as compiled batched rollouts.

Per task: ``N = min(num_envs, episodes)`` worlds are built once (``envs.make``, layout seeds from the
evaluation range of :mod:`dem_jax.evaluation.seeds`), and ``ceil(episodes / N)`` batches run through one
compiled :class:`~dem_jax.evaluation.rollout.Rollout` (only the first ``episodes`` worlds count). Each
world's instruction is a held-out *evaluation* paraphrase (``envs/paraphrases.py``, split ``"eval"``) with
the slot of the env's templated instruction filled in; language tokens are computed once per batch before
the rollout. Envs and compiled rollouts live in an :class:`EvalCache`, so repeated evaluations (training
hook) compile nothing new and keep memory flat.

``one_program=True`` runs every task in ONE mixed batch instead (``envs.make(list_of_tasks)``: the
kitchen model is shared, each world runs its own task's init / success / horizon): ``N`` worlds per task,
``T x N`` in all, world ``w`` doing task ``w mod T``; one compile for all tasks instead of one per task.
Every episode has the layout seed, kitchen layout, object placement and instruction of the same episode
of the per-task runs (only the policy / expert noise differs: it is drawn for ``T x N`` worlds); per-task
wall / compile times are the shared program's divided by ``T``.

Several tasks one at a time (the default form) share their programs too: one env of all the evaluated tasks
(``envs.make(list_of_tasks)``) with ``N`` worlds, reset with every world on the task at hand, so the reset, the
rollout's programs and the policy call are compiled once for all tasks instead of once per task
(``shared_programs=False``: one MJX env and program per task). The first task's ``compile_s`` holds the rollout's
compile, the others' are 0 (the reset compiles at the first reset, outside ``compile_s`` in either form).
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
    """Envs keyed by (task, N, S, seed_offset, render) and compiled rollouts keyed by env + policy + options."""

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
             log: Callable[[str], None] | None = print, compile_workers: int = 1,
             one_program: bool = False, done: Mapping[str, dict] | None = None,
             on_task: Callable[[str, dict], None] | None = None, progress: bool = False,
             shared_programs: bool = True, compile_only: bool = False) -> dict:
    """Closed-loop success of ``policy`` on ``tasks`` (see module docstring).

    Args:
      policy: a :class:`PolicyFn` or a reference policy name (``expert | random | zero``).
      params: the policy's params (default ``policy.params``); an argument of the compiled program.
      replan: actions executed per policy call (default: the policy's; forced to 1 for H = 1).
      max_steps: a cap on control steps per episode (default: none); each task still stops at its own horizon
        (with a program per task too: a cap above a task's horizon is that horizon).
      seed / seed_offset: PRNG seed of resets (batch b: ``PRNGKey(seed + 2b)``), policy noise
        (``PRNGKey(seed + 2b + 1)``) and instructions / the layout seed range (default: evaluation).
      video_dir, video_episodes: write MP4s of the first ``video_episodes`` episodes of every task.
      compile_workers: with ``shared_programs=False``, > 1: before task i rolls out, tasks i .. i +
        compile_workers - 1 are lowered (on this thread) and their XLA compiles run in up to this many threads
        while earlier tasks roll out, so the first results (and ``on_task`` saves) come after
        ``compile_workers`` lowerings, not after all; the results are the same as with 1.
      shared_programs: several tasks one at a time through one env of all of them, so one compile serves every
        task (module docstring); False: an env and programs per task (the form ``compile_workers`` overlaps).
      one_program: all tasks in one mixed batch and one compiled program (module docstring).
      done: entries of tasks already evaluated with these settings (``evaluate.py``'s partial results):
        those tasks are not run again and their entries are used as they are.
      on_task: called as ``on_task(task, entry)`` once each task's entry is final (to save it).
      progress: a tqdm bar (stderr) over all episodes, updated per batch, naming the task and whether it is
        compiling or rolling out; ``log`` lines are then written above it.
      compile_only: set up and compile the programs this evaluation runs (into JAX's persistent compilation
        cache, where one is set: a later evaluation with the same settings loads them) and roll nothing out.
        Returns ``{"policy", "config", "compiled": {task: {setup_s, compile_s, policy_compile_s}}, "totals":
        {"compile_s", "elapsed_s"}}``; with shared programs or one program only the first task is set up;
        ``done`` is ignored and ``on_task`` never called.
    Returns a JSON-able dict: ``policy``, ``config``, ``tasks`` (per task: successes, episodes, rate,
    stderr, mean_length, policy_ms_median/mean, setup_s (env, batch 0's reset + instructions, with their compiles;
    not in it when lowered ahead), compile_s (``policy_compile_s`` of it), wall_s, steps_per_s,
    per-episode seeds, instructions, success, length, its videos), ``categories``, ``average``, ``totals``
    (``done`` tasks' times included, except in ``elapsed_s``), ``videos``.
    """
    import envs
    if isinstance(policy, str) and policy not in REFERENCE_POLICIES:
        raise ValueError(f"unknown policy {policy!r}; expected a PolicyFn or one of {REFERENCE_POLICIES}")
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes={episodes} and num_envs={num_envs} must be >= 1")
    if video_episodes and video_dir is None:
        raise ValueError("video_episodes > 0 needs video_dir")
    if compile_workers < 1:
        raise ValueError(f"compile_workers={compile_workers} must be >= 1")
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
    todo = [t for t in names if t not in done]  # tasks evaluated one program each
    bar = Progress(len(names) * episodes, len(done) * episodes, log, enabled=progress)
    log = bar.write
    if one_program and len(todo) > 1:
        per_task = _one_program(policy, todo, episodes, n, resolution, replan, max_steps, seed, seed_offset,
                                prepared, video_dir, k_video, time_policy, cache, render, label, log, bar,
                                compile_only)
        for task in todo:
            if on_task is not None and not compile_only:
                on_task(task, per_task[task])
        todo = []

    group = tuple(names) if shared_programs and len(todo) > 1 else None  # the env all tasks share, if any
    if compile_only and group:
        todo = todo[:1]  # the first task compiles the programs every task shares

    def setup(task):
        env_key = (group or task, n, resolution, seed_offset, render)
        env = cache.env(*env_key)
        pol = cache.policy(policy, env_key, env)
        ro = cache.rollout(env_key, env, pol, replan=replan, max_steps=_step_cap(max_steps, env),
                           video_worlds=k_video, time_policy=time_policy)
        return env, pol, pol.params if prepared is None else prepared, ro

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

    pending, first = {}, {}  # task -> future of its compile / its batch-0 inputs (compile_workers > 1)
    pool, ahead = None, compile_workers if compile_workers > 1 and len(todo) > 1 and not group else 0
    lowered = 0  # todo[:lowered] are lowered, their compiles submitted to the pool

    def lower_ahead(upto: int) -> None:  # trace + lower here (Python), XLA compiles in the pool
        nonlocal lowered
        while lowered < min(upto, len(todo)):
            task = todo[lowered]
            bar.phase(task, "lowering")
            env, pol, p, ro = setup(task)
            first[task] = batch_inputs(env, pol, task, 0)
            state0, _, lang, k_roll = first[task]
            ro.lower(p, state0, lang, k_roll)
            pending[task] = pool.submit(ro.compile, p, state0, lang, k_roll)
            lowered += 1

    try:
        if ahead:
            from concurrent.futures import ThreadPoolExecutor
            pool = ThreadPoolExecutor(max_workers=compile_workers, thread_name_prefix="eval-compile")
        for i, task in enumerate(todo):
            if ahead:  # a window of `ahead` tasks: this one and the next ones lowered, compiling meanwhile
                lower_ahead(i + ahead)
            bar.phase(task, "building the env")
            t_set = time.perf_counter()
            env, pol, p, ro = setup(task)
            succ, length, seeds, texts, slots, lat, wall, steps, compile_s = [], [], [], [], [], [], 0.0, 0, 0.0
            task_videos: list[str] = []
            for b in range(batches):
                state0, (instr, slot), lang, k_roll = first.pop(task) if b == 0 and task in first else \
                    batch_inputs(env, pol, task, b)
                if b == 0:
                    setup_s = time.perf_counter() - t_set  # env build (once per env), reset, instructions + encoding
                    bar.phase(task, "compiling")
                    fresh = task in pending or not ro.compiled  # shared programs: 0 s after the first task
                    compile_s = pending.pop(task).result() if task in pending else ro.compile(p, state0, lang, k_roll)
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
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        bar.close()
    if not compile_only:
        per_task = {t: done[t] if t in done else per_task[t] for t in names}
    config = {"episodes": episodes, "num_envs": n, "resolution": resolution,
              "replan": next(iter(per_task.values()))["replan"], "max_steps": max_steps, "seed": seed,
              "seed_offset": seed_offset, "one_program": bool(one_program),
              "shared_programs": group is not None, "kitchen": kitchen_fingerprint()}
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
    """The rollout's ``max_steps`` in every form: the cap, at most ``env.horizon`` (each world still stops at its own
    task's horizon), or None (the horizon)."""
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


def _one_program(policy, names, episodes, n, resolution, replan, max_steps, seed, seed_offset, params,
                 video_dir, k_video, time_policy, cache, render, label, log, bar, compile_only=False) -> dict:
    """``evaluate(one_program=True)``: T tasks x n worlds in one mixed env; world w does task w mod T."""
    t_n, t_set = len(names), time.perf_counter()
    env_key = (tuple(names), t_n * n, resolution, seed_offset, render)
    env = cache.env(*env_key)
    pol = cache.policy(policy, env_key, env)
    ro = cache.rollout(env_key, env, pol, replan=replan, max_steps=_step_cap(max_steps, env),
                       video_worlds=k_video * t_n, time_policy=time_policy)
    p = pol.params if params is None else params
    res = {t: {"succ": [], "length": [], "seeds": [], "texts": [], "slots": [], "videos": []} for t in names}
    lat, wall, steps, compile_s = [], 0.0, 0, 0.0
    for b in range(math.ceil(episodes / n)):
        # World ti + j*T (task ti, its j-th world) gets the layout seed world j of a per-task run gets: the
        # same layouts, object placements and instructions as evaluating each task on its own.
        k_reset = jax.random.PRNGKey(seed + 2 * b)
        state0 = env.reset(k_reset, seeds=jnp.repeat(env.layout_seeds(k_reset, n), t_n))
        templated = env.instruction(state0)
        instr, slot = [""] * (t_n * n), [None] * (t_n * n)
        for ti, task in enumerate(names):
            for j, text in enumerate(eval_instructions(task, templated[ti::t_n], seed, b)):
                instr[ti + j * t_n] = text
            for j, value in enumerate(instruction_slots(task, templated[ti::t_n])):
                slot[ti + j * t_n] = value
        lang = pol.encode(instr) if pol.encode is not None else {}
        k_roll = jax.random.PRNGKey(seed + 2 * b + 1)
        if b == 0:
            setup_s = time.perf_counter() - t_set  # env, reset, instructions + their encoding
            bar.phase(f"{t_n} tasks", "compiling")
            compile_s = ro.compile(p, state0, lang, k_roll)
            if compile_only:
                return {names[0]: _compiled_entry(setup_s, compile_s, ro.policy_compile_s, ro)}
        bar.phase(f"{t_n} tasks", f"batch {b + 1}/{math.ceil(episodes / n)}")
        out = ro(p, state0, lang, k_roll)
        keep = min(n, episodes - b * n)
        bar.update(keep * t_n)
        for ti, task in enumerate(names):
            idx = np.arange(ti, t_n * n, t_n)[:keep]
            r = res[task]
            r["succ"] += out["success"][idx].tolist()
            r["length"] += out["length"][idx].tolist()
            r["seeds"] += out["seed"][idx].tolist()
            r["texts"] += [instr[i] for i in idx]
            r["slots"] += [slot[i] for i in idx]
            if b == 0 and k_video:
                from dem_jax.evaluation.video import write_task_videos
                r["videos"] = write_task_videos(video_dir, task, out, idx[:k_video], instr, env.control_dt)
        lat += out["policy_ms"].tolist()
        wall += out["wall_s"]
        steps += out["world_steps"]
    per_task = {}
    for task in names:  # each task's share of the one program: compile, wall time and world-steps / T
        r = res[task]
        per_task[task] = _task_entry(task, r["succ"], r["length"], r["seeds"], r["texts"], r["slots"], lat,
                                     compile_s / t_n, wall / t_n, steps // t_n, n, math.ceil(episodes / n), ro.replan)
        per_task[task].update(videos=r["videos"], setup_s=setup_s / t_n)
        _log_entry(log, label, task, per_task[task])
    return per_task
