"""Layout seed ranges: demonstrations and closed-loop evaluation never share a kitchen.

``envs.KitchenEnv.reset`` draws each world's layout seed as ``randint(0, SEED_SPAN) + seed_offset``
(int32). Demonstrations (``dem_jax/data/collect.py``, ``envs.make`` default) use ``seed_offset = 0``, i.e. seeds
in ``[0, 2**30)``; evaluation uses ``seed_offset = 2**30``, i.e. seeds in ``[2**30, 2**31)``. The two
half-open ranges are disjoint and both fit int32.
"""
from __future__ import annotations

#: width of the range ``KitchenEnv.reset`` draws layout seeds from.
SEED_SPAN = 2 ** 30
#: ``seed_offset`` of demonstration collection (the ``envs.default_config`` default).
DEMO_SEED_OFFSET = 0
#: ``seed_offset`` of closed-loop evaluation.
EVAL_SEED_OFFSET = 2 ** 30

DEMO_SEEDS = range(DEMO_SEED_OFFSET, DEMO_SEED_OFFSET + SEED_SPAN)
EVAL_SEEDS = range(EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + SEED_SPAN)


def seed_split(seed: int) -> str:
    """"demo" or "eval" for a layout seed; ValueError for a seed in neither range."""
    if seed in DEMO_SEEDS:
        return "demo"
    if seed in EVAL_SEEDS:
        return "eval"
    raise ValueError(f"layout seed {seed} is in neither the demo {DEMO_SEEDS} nor the eval {EVAL_SEEDS} range")
