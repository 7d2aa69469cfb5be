"""Test configuration: XLA flags before jax starts, CPU only, deterministic matmuls."""
import os

import numpy as np
import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from envs import runtime  # noqa: E402

runtime.configure()


@pytest.fixture(scope="session")
def env():
    """A mixed-task kitchen env with one world per implemented task, 32 px cameras (compiled once per session)."""
    import envs
    return envs.make(sorted(envs.TASKS), num_worlds=len(envs.TASKS), resolution=32, render=True)


@pytest.fixture(scope="session")
def state0(env):
    import jax
    return env.reset(jax.random.PRNGKey(0))


@pytest.fixture
def world_of():
    """world_of(env, state, name) -> the index of the (first) world running task `name`."""
    def find(env, state, name):
        names = [env.tasks[t].name for t in np.asarray(state.info["task_id"])]
        return names.index(name)
    return find
