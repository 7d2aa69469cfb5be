"""evaluate(compile_workers=W): the order in which tasks are lowered, compiled and rolled out (with a cache whose
envs and rollouts only record what the runner asks of them, so no MJX program is built)."""
import threading
from types import SimpleNamespace

import numpy as np
import pytest

import envs
from dem_jax.evaluation import runner

TASKS = ["TurnOnMicrowave", "CloseFridge", "TurnOnElectricKettle", "OpenStandMixerHead"]


class _Rollout:
    replan = 1

    def __init__(self, task, n, events, lock):
        self.task, self.n, self.events, self.lock = task, n, events, lock

    def _log(self, what):
        with self.lock:
            self.events.append((what, self.task))

    def lower(self, *args):
        self._log("lower")

    def compile(self, *args):
        self._log("compile")
        return 0.25

    def __call__(self, *args):
        self._log("run")
        n = self.n
        return {"success": np.zeros(n, bool), "length": np.full(n, 2), "seed": np.arange(n),
                "policy_ms": np.zeros(0), "wall_s": 0.5, "world_steps": 2 * n}


class _Cache:
    """EvalCache's interface: env / policy / rollout per task, each recording into ``events``."""

    def __init__(self):
        self.events, self.lock, self.rollouts = [], threading.Lock(), {}

    def env(self, task, num_worlds, resolution, seed_offset, render):
        text = envs.TASKS[task]().instruction(0)
        return SimpleNamespace(reset=lambda key: key, instruction=lambda state: [text] * num_worlds)

    def policy(self, policy, env_key, env):
        return SimpleNamespace(params=None, encode=None)

    def rollout(self, env_key, env, policy, **options):
        task, n = env_key[0], env_key[1]
        return self.rollouts.setdefault(task, _Rollout(task, n, self.events, self.lock))


@pytest.mark.parametrize("workers", [1, 2])
def test_tasks_roll_out_after_a_window_of_lowerings(workers):
    cache, saved = _Cache(), []
    res = runner.evaluate("zero", tasks=TASKS, episodes=2, num_envs=2, resolution=16, cache=cache, log=None,
                          compile_workers=workers, on_task=lambda t, e: saved.append((t, len(cache.events))))
    ev = cache.events
    assert [t for t, _ in saved] == TASKS and list(res["tasks"]) == TASKS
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
        assert saved[0][1] < ev.index(("lower", TASKS[-1]))
