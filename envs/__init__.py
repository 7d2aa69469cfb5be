"""MJX kitchen suite (RoboCasa-style tasks on a PandaOmron). See docs/kitchen.md.

Importing this package applies the process-level XLA settings of :mod:`envs.runtime` (``dem_jax`` applies them
through it too); the env API (``make``, ``expert``, ``TASKS``, ...) loads MuJoCo on first use.
"""
from envs import runtime

runtime.configure()

__all__ = ["CATEGORIES", "TASKS", "KitchenEnv", "State", "default_config", "expert", "make"]


def __getattr__(name: str):
    """The env API, imported on first use (``import envs.runtime`` alone loads no MuJoCo)."""
    if name in ("KitchenEnv", "State"):
        from envs import env
        return getattr(env, name)
    if name in __all__:
        from envs import registry
        return getattr(registry, name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")
