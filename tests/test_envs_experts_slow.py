"""Acceptance: every task's expert succeeds on >= 95% of 208 randomised kitchens (13 batches of 16; slow)."""
import pytest

import envs
from envs.expert_eval import evaluate


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(envs.TASKS))
def test_expert_success_200_seeds(task):
    r = evaluate(task, seeds=208, max_steps=400, batch=16)
    assert r["success_at_reset"] <= 0.01, r
    assert not r["nan"], r
    assert r["success"] >= 0.95, r


@pytest.mark.slow
def test_random_actions_rarely_succeed():
    """Uniform random actions over a full horizon succeed on <= 3/16 worlds of every task (16 worlds each).

    A guard against success predicates that flailing meets often (CloseFridge's whole-panel door: 8/16), not a
    fine measurement: measured random rates are 0-6 % (TurnOnElectricKettle 11/192 = 5.7 %, two 96-world samples
    of 3 and 8, the fingers sweeping the lever down; microwave 3/96, random base drift parking the gripper on the
    button; faucet 1/32). At 5.7 % a 16-world sample reaches 4 or more wins with probability 1.1 % (3 or more:
    5.9 %; the 18-task kitchen's sample had 3, and the limit was 2 until 2026-12-21); a predicate met at 30 %
    fails 75 % of the time, at 50 % 99 %.
    The tasks run as one mixed env (16 worlds each, one compile: ~28 min on a 2-core CPU against ~48 min for an
    env per task); each task's wins are read at its own horizon.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem_jax.evaluation.policies import reference_policy

    names, per = sorted(envs.TASKS), 16
    env = envs.make(names, num_worlds=per * len(names), render=False)
    random_act = reference_policy("random", env).act   # the policy `evaluate.py --policy random` runs
    task_of = np.repeat(np.arange(len(names)), per)
    s = env.reset(jax.random.PRNGKey(7), jnp.asarray(task_of, jnp.int32))
    assert np.asarray(s.info["task_id"]).tolist() == task_of.tolist()
    assert env.task_horizons.tolist() == [envs.TASKS[t]().horizon for t in names]  # each world's own horizon
    rng, wins = jax.random.PRNGKey(8), {}
    for step in range(1, env.horizon + 1):
        rng, k = jax.random.split(rng)
        s = env.step_physics(s, random_act(None, s, None, k)[:, 0])
        for ti, t in enumerate(names):
            if env.task_horizons[ti] == step:
                wins[t] = int(np.asarray(s.metrics["success_ever"])[task_of == ti].sum())
    assert sorted(wins) == names
    assert all(n <= 3 for n in wins.values()), wins
