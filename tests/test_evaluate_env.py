"""evaluate() against the real MJX kitchen: evaluation layouts are unseen, reference policies (slow: each
compiled MJX rollout takes ~1 min on a 2-core CPU; the default suite covers the real env through
tests/test_envs_core.py; tests/test_evaluate_notebook.py runs the notebook, which asserts that its layouts come
from the eval range)."""
import numpy as np
import pytest

import envs
from dem_jax.evaluation import DEMO_SEED_OFFSET, EVAL_SEED_OFFSET, EvalCache, evaluate
from dem_jax.evaluation.seeds import seed_split

TASK = "OpenDrawer"


@pytest.mark.slow
def test_eval_layouts_come_from_the_eval_range_and_demos_from_the_demo_range():
    cache = EvalCache()
    kw = dict(tasks=[TASK], episodes=3, num_envs=2, resolution=32, max_steps=2, time_policy=False, log=None,
              cache=cache)
    r = evaluate("zero", **kw)
    e = r["tasks"][TASK]
    assert len(e["episode_seeds"]) == 3 and all(seed_split(s) == "eval" for s in e["episode_seeds"])
    assert len(set(e["episode_seeds"])) == 3
    assert e["successes"] == 0 and e["episode_length"] == [2, 2, 2]
    assert cache.envs[(TASK, 2, 32, EVAL_SEED_OFFSET, False)].seed_offset == EVAL_SEED_OFFSET
    # The demo collector's env (envs.make defaults) draws from the demo range.
    assert envs.make(TASK, num_worlds=2, render=False).seed_offset == DEMO_SEED_OFFSET


@pytest.mark.slow
def test_expert_matches_the_suite_on_the_same_seeds_and_random_fails():
    from envs.expert_eval import evaluate as suite_eval
    n, steps = 8, 300
    suite = suite_eval(TASK, seeds=n, max_steps=steps)
    r = evaluate("expert", tasks=[TASK], episodes=n, num_envs=n, resolution=32, max_steps=steps,
                 seed_offset=DEMO_SEED_OFFSET, time_policy=False, log=None)
    e = r["tasks"][TASK]
    assert all(seed_split(s) == "demo" for s in e["episode_seeds"])
    assert abs(e["success_rate"] - suite["success"]) <= 2 / n, (e["success_rate"], suite["success"])
    assert e["success_rate"] >= 0.75
    rnd = evaluate("random", tasks=[TASK], episodes=n, num_envs=n, resolution=32, max_steps=steps,
                   time_policy=False, log=None)
    assert rnd["tasks"][TASK]["success_rate"] <= 1 / n
    assert np.mean(rnd["tasks"][TASK]["episode_length"]) > 0.9 * steps


@pytest.mark.slow
def test_shared_programs_give_each_tasks_own_env_results():
    """Several tasks through one env of both, compiled once: the same episodes and outcomes as each task evaluated
    alone through its own env (the per-task programs of before, each compiled on its own)."""
    tasks = [TASK, "TurnOnMicrowave"]
    kw = dict(episodes=3, num_envs=3, resolution=32, max_steps=30, time_policy=False, log=None)
    alone = {task: evaluate("expert", tasks=[task], **kw) for task in tasks}
    shared = evaluate("expert", tasks=tasks, **kw)
    assert shared["config"]["shared_programs"] and not alone[TASK]["config"]["shared_programs"]
    assert list(shared["tasks"]) == tasks
    for task in tasks:
        a, b = alone[task]["tasks"][task], shared["tasks"][task]
        for key in ("episode_seeds", "episode_success", "episode_length", "instructions", "episode_slot"):
            assert a[key] == b[key], (task, key)
        assert a["compile_s"] > 0
    assert shared["tasks"][TASK]["compile_s"] > 0 and shared["tasks"]["TurnOnMicrowave"]["compile_s"] == 0
    micro, drawer = (alone[t]["tasks"][t] for t in ("TurnOnMicrowave", TASK))
    assert any(micro["episode_success"])  # the short task succeeds within 30 steps
    assert not all(drawer["episode_success"])  # the drawer takes ~40 steps: 30 is too short
