"""evaluate() with several tasks: one env and one compile for all of them, each batch reset on the task at hand; a
single task: its own env (with a cache whose envs and rollouts only record what the runner asks of them, so no MJX
program is built)."""
import time
from types import SimpleNamespace

import numpy as np
import pytest

import envs
from dem_jax.evaluation import runner

TASKS = ["TurnOnMicrowave", "CloseFridge", "TurnOnElectricKettle", "OpenStandMixerHead"]


class _Rollout:
    replan, policy_compile_s = 1, 0.125

    def __init__(self, task, n, events):
        self.task, self.n, self.events = task, n, events
        self.compiled = False

    def _log(self, what):
        self.events.append((what, self.task))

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
        self.events, self.rollouts, self.options = [], {}, {}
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
        return self.rollouts.setdefault(task, _Rollout(task, n, self.events))


def test_shared_programs_compile_once_for_all_tasks():
    cache, saved = _Cache(), []
    res = runner.evaluate("zero", tasks=TASKS, episodes=4, num_envs=2, resolution=16, cache=cache, log=None,
                          on_task=lambda t, e: saved.append(t))
    ev = cache.events
    group = tuple(TASKS)
    assert res["config"]["shared_programs"] and saved == TASKS and list(res["tasks"]) == TASKS
    assert {e for e in ev if e[0] == "env"} == {("env", group)}  # one env of all tasks (the cache keeps it)
    assert len(cache.rollouts) == 1 and ev.count(("compile", group)) == 1
    # every batch reset with all its worlds on the task at hand (the fake env checks the ids), in task order
    assert [t for what, t in ev if what == "reset"] == [t for t in TASKS for _ in range(2)]
    assert [t for what, t in ev if what == "run"] == [group] * 8
    # the one compile is the first task's; the others compiled nothing
    assert [res["tasks"][t]["compile_s"] for t in TASKS] == [0.25, 0.0, 0.0, 0.0]
    assert [res["tasks"][t]["policy_compile_s"] for t in TASKS] == [0.125, 0.0, 0.0, 0.0]
    # set-up (env, reset, instructions of batch 0) is timed per task apart from the compile: the first reset's
    # "compile" lands in the first task's setup_s
    slow = runner.evaluate("zero", tasks=TASKS[:2], episodes=2, num_envs=2, resolution=16, cache=_Cache(0.3),
                           log=None)
    assert slow["tasks"][TASKS[0]]["setup_s"] >= 0.3 and slow["tasks"][TASKS[1]]["setup_s"] >= 0.0
    # a single task keeps its own env
    alone = _Cache()
    one = runner.evaluate("zero", tasks=TASKS[:1], episodes=2, num_envs=2, resolution=16, cache=alone, log=None)
    assert not one["config"]["shared_programs"] and [e for e in alone.events if e[0] == "env"] == [("env", TASKS[0])]


def test_the_removed_execution_modes_are_gone():
    """One execution mode (docs/evaluation.md, "Execution mode"): no per-task programs, compile threads or one
    mixed program, neither in evaluate() nor on evaluate.py's command line (a usage error, exit 2)."""
    import inspect

    import evaluate as cli
    params = inspect.signature(runner.evaluate).parameters
    assert not {"shared_programs", "compile_workers", "one_program"} & set(params)
    for flag in (["--program-per-task"], ["--compile-workers", "2"], ["--one-program"]):
        with pytest.raises(SystemExit) as e:
            cli.parse_args(["--policy", "zero", "--tasks", TASKS[0], *flag])
        assert e.value.code == 2, flag


def test_max_steps_caps_each_task_at_its_horizon():
    # TurnOnMicrowave: horizon 450, CloseFridge 900. In the shared env (whose worlds stop at their own task's
    # horizon) a cap of 600 is 600 and one of 2000 the env's horizon (the longest task's); a task alone caps at its
    # own horizon (a cap above it used to raise); in no case an error
    horizons = [envs.TASKS[t]().horizon for t in TASKS[:2]]
    assert horizons == [450, 900]
    for tasks, cap, want in [(TASKS[:2], 600, 600), (TASKS[:2], 2000, 900), (TASKS[:1], 600, 450),
                             (TASKS[:1], 2000, 450)]:
        cache = _Cache()
        runner.evaluate("zero", tasks=tasks, episodes=2, num_envs=2, resolution=16, cache=cache, log=None,
                        max_steps=cap)
        program = tuple(tasks) if len(tasks) > 1 else tasks[0]
        assert {t: o["max_steps"] for t, o in cache.options.items()} == {program: want}, (tasks, cap)
    for tasks in (TASKS[:2], TASKS[:1]):
        with pytest.raises(ValueError, match="max_steps=0"):
            runner.evaluate("zero", tasks=tasks, episodes=2, num_envs=2, resolution=16, cache=_Cache(), log=None,
                            max_steps=0)


@pytest.mark.parametrize("tasks", [TASKS, TASKS[:1]])
def test_compile_only_compiles_the_evaluations_programs_and_rolls_nothing_out(tasks):
    """evaluate(compile_only=True) compiles the programs the evaluation with the same options runs (the shared env's
    once, by its first task; a single task's own), rolls nothing out and saves nothing; the evaluation after it, with
    the same cache, compiles nothing more (with the persistent cache, a later process loads them the same way)."""
    cache, saved = _Cache(), []
    kw = dict(tasks=tasks, episodes=4, num_envs=2, resolution=16, cache=cache, log=None)
    res = runner.evaluate("zero", **kw, compile_only=True, on_task=lambda t, e: saved.append(t))
    ev = list(cache.events)
    program = tuple(tasks) if len(tasks) > 1 else tasks[0]
    assert list(res["compiled"]) == tasks[:1] and not saved and "tasks" not in res
    assert res["config"]["shared_programs"] == (len(tasks) > 1)
    assert [t for what, t in ev if what == "compile"] == [program]
    assert not [e for e in ev if e[0] == "run"] and res["totals"]["compile_s"] == 0.25
    assert all(e["setup_s"] >= 0 and e["policy_compile_s"] == 0.125 for e in res["compiled"].values())
    full = runner.evaluate("zero", **kw)
    assert list(full["tasks"]) == tasks and not [e for e in cache.events[len(ev):] if e[0] == "compile"]
    assert len([e for e in cache.events[len(ev):] if e[0] == "run"]) == 2 * len(tasks)
