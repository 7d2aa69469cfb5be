"""NavigateKitchen (navigation): drive the base in front of a named fixture.

Success (RoboCasa): base within 0.20 m (xy) of the target pose and cos(delta yaw) >= 0.98.
The robot starts in front of another fixture with a random heading. Expert: base-mode velocity
commands toward the target pose (proportional, random gain), arm held.
goal: [0:2] target base xy (m), [2] target yaw (rad), [3] expert gain.
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs.tasks import base

NAMES = ("stove", "sink", "microwave", "coffee machine", "cutting board")
STAND_X = -0.05   # base x in front of a fixture (m)


class NavigateKitchen(base.Task):
    name = "NavigateKitchen"
    category = "navigation"
    horizon = 450
    templates = tuple(f"Navigate to the {n}." for n in NAMES)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        start = jax.random.randint(k[0], (), 0, len(NAMES))
        target = (start + jax.random.randint(k[1], (), 1, len(NAMES))) % len(NAMES)
        fy = layout["fixture_y"]
        qpos = base.place_robot(ctx, qpos0, STAND_X + base.uniform(k[2], -0.35, -0.1),
                                fy[start] + base.uniform(k[3], -0.15, 0.15),
                                base.uniform(k[4], -0.6, 0.6))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(STAND_X).at[1].set(fy[target])
        goal = goal.at[3].set(base.uniform(k[6], 1.5, 2.5))
        return qpos, goal, target.astype(jp.int32)

    def success(self, ctx, d, info):
        q = d.qpos[ctx.ids.base_q]
        g = info["goal"]
        return (jp.linalg.norm(q[:2] - g[:2]) < 0.20) & (jp.cos(q[2] - g[2]) >= 0.98)

    def expert(self, ctx, d, info, rng):
        g = info["goal"]
        a = base.base_action(ctx, d, g[:2], g[2], g[3])
        noise = 0.05 * jax.random.normal(rng, (3,))
        return a.at[0:3].set(jp.clip(a[0:3] + noise, -1, 1))
