"""evaluate(compile_workers=W) with a program per task: the order in which tasks are lowered, compiled and rolled
out; evaluate(shared_programs=True): one env and one compile for all tasks, each reset on the task at hand (with a
cache whose envs and rollouts only record what the runner asks of them, so no MJX program is built)."""
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import envs
from dem_jax.evaluation import runner

TASKS = ["TurnOnMicrowave", "CloseFridge", "TurnOnElectricKettle", "OpenStandMixerHead"]


class _Rollout:
    replan, policy_compile_s = 1, 0.125

    def __init__(self, task, n, events, lock):
        self.task, self.n, self.events, self.lock = task, n, events, lock
        self.compiled = False

    def _log(self, what):
        with self.lock:
            self.events.append((what, self.task))

    def lower(self, *args):
        self._log("lower")

    def compile(self, *args):
        if not self.compiled:
            self._log("compile")
        self.compiled = True
        return 0.25

    def __call__(self, *args):
        self._log("run")
        n = self.n
        return {"success": np.zeros(n, bool), "length": np.full(n, 2), "seed": np.arange(n),
                "policy_ms": np.zeros(0), "wall_s": 0.5, "world_steps": 2 * n}


class _Cache:
    """EvalCache's interface: env / policy / rollout per task, each recording into ``events``."""

    def __init__(self, first_reset_s=0.0):
        self.events, self.lock, self.rollouts, self.options = [], threading.Lock(), {}, {}
        self.first_reset_s = first_reset_s  # the first reset sleeps this long (as a reset's compile would)

    def env(self, task, num_worlds, resolution, seed_offset, render):
        """One task's env, or (a tuple of names) the env they share: reset(key, task_ids) on a task of it."""
        group = task if isinstance(task, tuple) else (task,)
        self.events.append(("env", task))

        def reset(key, task_ids=None):
            tid = 0 if task_ids is None else int(task_ids[0])
            assert task_ids is None or np.asarray(task_ids).tolist() == [tid] * num_worlds
            if not any(e[0] == "reset" for e in self.events):
                time.sleep(self.first_reset_s)
            self.events.append(("reset", group[tid]))
            return group[tid]

        return SimpleNamespace(reset=reset, instruction=lambda state: [envs.TASKS[state]().instruction(0)] * num_worlds,
                               horizon=max(envs.TASKS[t]().horizon for t in group))

    def policy(self, policy, env_key, env):
        return SimpleNamespace(params=None, encode=None)

    def rollout(self, env_key, env, policy, **options):
        task, n = env_key[0], env_key[1]
        self.options[task] = options
        return self.rollouts.setdefault(task, _Rollout(task, n, self.events, self.lock))


@pytest.mark.parametrize("workers", [1, 2])
def test_tasks_roll_out_after_a_window_of_lowerings(workers):
    cache, saved = _Cache(), []
    res = runner.evaluate("zero", tasks=TASKS, episodes=2, num_envs=2, resolution=16, cache=cache, log=None,
                          compile_workers=workers, on_task=lambda t, e: saved.append((t, len(cache.events))),
                          shared_programs=False)
    ev = [e for e in cache.events if e[0] in ("lower", "compile", "run")]
    assert [t for t, _ in saved] == TASKS and list(res["tasks"]) == TASKS
    assert not res["config"]["shared_programs"] and [e for e in cache.events if e[0] == "env"][0] == ("env", TASKS[0])
    runs = [t for what, t in ev if what == "run"]
    assert runs == TASKS and all(res["tasks"][t]["compile_s"] == 0.25 for t in TASKS)
    for t in TASKS:  # each task lowered (when threaded) and compiled once, before its rollout
        i_run = ev.index(("run", t))
        assert ev.count(("compile", t)) == 1 and ev.index(("compile", t)) < i_run
        assert ev.count(("lower", t)) == (workers > 1)
        if workers > 1:
            assert ev.index(("lower", t)) < ev.index(("compile", t))
    if workers > 1:
        # task i rolls out once tasks i .. i + W - 1 are lowered, and no later one: the first results (and
        # their saves) do not wait for every task's lowering
        for i, t in enumerate(TASKS):
            lowered = [u for what, u in ev[:ev.index(("run", t))] if what == "lower"]
            assert lowered == TASKS[:min(i + workers, len(TASKS))], (t, lowered)
        assert saved[0][1] < cache.events.index(("lower", TASKS[-1]))


@pytest.mark.parametrize("workers", [1, 2])
def test_shared_programs_compile_once_for_all_tasks(workers):
    cache, saved = _Cache(), []
    res = runner.evaluate("zero", tasks=TASKS, episodes=4, num_envs=2, resolution=16, cache=cache, log=None,
                          compile_workers=workers, on_task=lambda t, e: saved.append(t))
    ev = cache.events
    group = tuple(TASKS)
    assert res["config"]["shared_programs"] and saved == TASKS and list(res["tasks"]) == TASKS
    assert {e for e in ev if e[0] == "env"} == {("env", group)}  # one env of all tasks (the cache keeps it)
    assert len(cache.rollouts) == 1 and ev.count(("compile", group)) == 1 and ("lower", group) not in ev
    # every batch reset with all its worlds on the task at hand (the fake env checks the ids), in task order
    assert [t for what, t in ev if what == "reset"] == [t for t in TASKS for _ in range(2)]
    assert [t for what, t in ev if what == "run"] == [group] * 8
    # the one compile is the first task's; the others compiled nothing
    assert [res["tasks"][t]["compile_s"] for t in TASKS] == [0.25, 0.0, 0.0, 0.0]
    assert [res["tasks"][t]["policy_compile_s"] for t in TASKS] == [0.125, 0.0, 0.0, 0.0]
    # set-up (env, reset, instructions of batch 0) is timed per task apart from the compile: the first reset's
    # "compile" lands in the first task's setup_s
    slow = runner.evaluate("zero", tasks=TASKS[:2], episodes=2, num_envs=2, resolution=16, cache=_Cache(0.3),
                           log=None, compile_workers=workers)
    assert slow["tasks"][TASKS[0]]["setup_s"] >= 0.3 and slow["tasks"][TASKS[1]]["setup_s"] >= 0.0
    # a single task keeps its own env
    one = runner.evaluate("zero", tasks=TASKS[:1], episodes=2, num_envs=2, resolution=16, cache=_Cache(), log=None)
    assert not one["config"]["shared_programs"]


@pytest.mark.parametrize("shared", [False, True])
def test_max_steps_caps_each_task_at_its_horizon_in_both_forms(shared):
    # TurnOnMicrowave: horizon 450, CloseFridge 900. A cap of 600 is 450 / 600 with a program per task (it used to
    # raise for the short task there) and 600 in the shared env (whose worlds stop at their own task's horizon);
    # one of 2000 is each env's horizon (the shared env's: the longest task's), in neither form an error
    horizons = [envs.TASKS[t]().horizon for t in TASKS[:2]]
    assert horizons == [450, 900]
    for cap, want in [(600, (450, 600, 600)), (2000, (450, 900, 900))]:
        cache = _Cache()
        runner.evaluate("zero", tasks=TASKS[:2], episodes=2, num_envs=2, resolution=16, cache=cache, log=None,
                        max_steps=cap, shared_programs=shared)
        caps = {t: o["max_steps"] for t, o in cache.options.items()}
        assert caps == ({tuple(TASKS[:2]): want[2]} if shared else {TASKS[0]: want[0], TASKS[1]: want[1]})
    with pytest.raises(ValueError, match="max_steps=0"):
        runner.evaluate("zero", tasks=TASKS[:2], episodes=2, num_envs=2, resolution=16, cache=_Cache(), log=None,
                        max_steps=0, shared_programs=shared)


@pytest.mark.parametrize("shared,workers", [(True, 1), (False, 1), (False, 2)])
def test_compile_only_compiles_the_evaluations_programs_and_rolls_nothing_out(shared, workers):
    """evaluate(compile_only=True) compiles the programs the evaluation with the same options runs (the shared env's
    once, by its first task; else each task's), rolls nothing out and saves nothing; the evaluation after it, with
    the same cache, compiles nothing more (with the persistent cache, a later process loads them the same way)."""
    cache, saved = _Cache(), []
    kw = dict(tasks=TASKS, episodes=4, num_envs=2, resolution=16, cache=cache, log=None, compile_workers=workers,
              shared_programs=shared)
    res = runner.evaluate("zero", **kw, compile_only=True, on_task=lambda t, e: saved.append(t))
    ev = list(cache.events)
    programs = [tuple(TASKS)] if shared else TASKS
    assert list(res["compiled"]) == (TASKS[:1] if shared else TASKS) and not saved and "tasks" not in res
    assert sorted(t for what, t in ev if what == "compile") == sorted(programs)
    assert not [e for e in ev if e[0] == "run"] and res["totals"]["compile_s"] == 0.25 * len(programs)
    assert all(e["setup_s"] >= 0 and e["policy_compile_s"] == 0.125 for e in res["compiled"].values())
    full = runner.evaluate("zero", **kw)
    assert list(full["tasks"]) == TASKS and not [e for e in cache.events[len(ev):] if e[0] == "compile"]
    assert len([e for e in cache.events[len(ev):] if e[0] == "run"]) == 2 * len(TASKS)


def test_compile_only_with_one_program_compiles_it_once():
    cache = _Cache()
    shared_env = cache.env

    def env(task, num_worlds, *rest):  # the mixed batch of one_program: world w does task w mod T
        e = shared_env(task, num_worlds, *rest)
        e.layout_seeds = lambda key, n: np.arange(n)
        e.reset = lambda key, seeds=None: cache.events.append(("reset", task)) or task
        e.instruction = lambda state: [envs.TASKS[task[w % len(task)]]().instruction(0) for w in range(num_worlds)]
        return e
    cache.env = env
    res = runner.evaluate("zero", tasks=TASKS, episodes=4, num_envs=2, resolution=16, cache=cache, log=None,
                          one_program=True, compile_only=True, on_task=lambda t, e: pytest.fail("saved"))
    assert list(res["compiled"]) == TASKS[:1] and res["config"]["one_program"]
    assert [e for e in cache.events if e[0] in ("compile", "run")] == [("compile", tuple(TASKS))]
