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
