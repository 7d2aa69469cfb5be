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
    """Uniform random actions over a full horizon succeed on <= 2/16 worlds of every task (one batch of 16 each).

    A guard against success predicates that flailing meets often, not a fine measurement: measured random rates
    are 0-3 % (96 microwave episodes: 3 wins, random base drift parking the gripper on the button; faucet 1/32).
    """
    import jax

    from dem_jax.evaluation.policies import reference_policy

    wins = {}
    for task in sorted(envs.TASKS):
        env = envs.make(task, num_worlds=16, render=False)
        random_act = reference_policy("random", env).act   # the policy `evaluate.py --policy random` runs
        s = env.reset(jax.random.PRNGKey(7))
        rng = jax.random.PRNGKey(8)
        for _ in range(env.horizon):
            rng, k = jax.random.split(rng)
            s = env.step_physics(s, random_act(None, s, None, k)[:, 0])
        wins[task] = int(s.metrics["success_ever"].sum())
    assert all(n <= 2 for n in wins.values()), wins
