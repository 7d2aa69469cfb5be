"""The mixed env's per-task horizons, on which the evaluation's shared programs rely (each world of the env of
all evaluated tasks stops at its own task's horizon; slow: the compiled MJX step takes ~1 min on a 2-core CPU)."""
import jax
import jax.numpy as jp
import numpy as np
import pytest

import envs

TASKS = ["TurnOnMicrowave", "OpenDrawer"]  # horizons 450 and 750


@pytest.mark.slow
def test_mixed_env_ends_each_world_at_its_own_tasks_horizon():
    env = envs.make(TASKS, num_worlds=2, render=False)
    assert env.horizon == 750 and env.task_horizons.tolist() == [450, 750]
    s = env.reset(jax.random.PRNGKey(0))
    assert np.asarray(s.info["task_id"]).tolist() == [0, 1]
    s = s.replace(info=dict(s.info, step=jp.full((2,), 449, jp.int32)))
    s = env.step_physics(s, jp.zeros((2, 12)))
    assert np.asarray(s.done).tolist() == [True, False]  # step 450: the microwave world's horizon only
    assert envs.make(TASKS[0], num_worlds=1, render=False, horizon=20).task_horizons.tolist() == [20]
