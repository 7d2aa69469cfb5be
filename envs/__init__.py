"""MJX kitchen suite (RoboCasa-style tasks on a PandaOmron). See docs/kitchen.md."""
from dem_jax import runtime

runtime.configure()

from envs.env import KitchenEnv, State  # noqa: E402
from envs.registry import CATEGORIES, TASKS, default_config, expert, make  # noqa: E402

__all__ = ["CATEGORIES", "TASKS", "KitchenEnv", "State", "default_config", "expert", "make"]
