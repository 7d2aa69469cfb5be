"""CoffeeSetupMug (insertion): put the mug on the coffee machine's drip tray, under the spout.

Success (RoboCasa): mug within 0.04 m (xy) and 0.10 m (z) of the receptacle site `coffee_site`
and the gripper far (ee > 0.25 m from the mug). The mug starts on the counter beside the machine
(either side, random yaw); the robot stands between the mug and the machine.
Expert (`envs.tasks.pick_place.expert`): grasp the mug body from above, lift over the tray lip,
carry above the site, lower to 4 mm above the tray, wait until the mug is still (a tall mug let go
while swinging tips over), release, retreat up and back.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial mug centre, [4] grasp yaw,
[5:7] place xy = site xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

TRAY_Z = km.COUNTER_Z + 0.012                 # drip tray top (m)
PLACE_Z = TRAY_Z + km.MUG_HALF[2] + 0.004     # mug centre at release (m): bottom 4 mm above the tray
PLACE_TOL = (0.02, 0.008)                     # release within 20 mm (xy) / 8 mm (z) of the place point
SETTLE = 0.05                                 # ... and once the mug moves slower than this (m/s)
CARRY_Z = TRAY_Z + km.MUG_HALF[2] + 0.05      # mug centre while carrying (m)
RETREAT = jp.array([-0.26, 0.0, 0.14])


def site_pos(ctx, d):
    return d.site_xpos[ctx.ids.site["coffee_site"]]


def mug_at_site(ctx, d):
    err = d.xpos[ctx.ids.body["mug"]] - site_pos(ctx, d)
    return (jp.linalg.norm(err[:2]) < 0.04) & (jp.abs(err[2]) < 0.10)


class CoffeeSetupMug(base.Task):
    name = "CoffeeSetupMug"
    category = "insertion"
    horizon = 600
    templates = ("Pick the mug from the counter and place it under the coffee machine dispenser.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 10)
        cy = layout["fixture_y"][km.COUNTER_FIXTURES.index("coffee")]
        side = jp.where(jax.random.bernoulli(k[0]), 1.0, -1.0)
        yaw = base.uniform(k[3], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], 0.0, 0.04),
                                cy + side * 0.1 + base.uniform(k[2], -0.05, 0.05), yaw,
                                torso=base.uniform(k[4], 0.1, 0.2))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        mug = jp.array([base.uniform(k[6], 0.50, 0.60), cy + side * base.uniform(k[7], 0.17, 0.22),
                        km.COUNTER_Z + km.MUG_HALF[2] + 0.003])
        mug_yaw = base.uniform(k[8], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.mug_q, mug, mug_yaw)
        site_xy = jp.array([km.COFFEE_SITE[0], cy + km.COFFEE_SITE[1]])
        goal = pick_place.make_goal(k[9], mug.at[2].add(-0.003), mug_yaw, yaw, site_xy)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        far = base.gripper_far(ctx, d, d.xpos[ctx.ids.body["mug"]], 0.25)
        return mug_at_site(ctx, d) & far

    def expert(self, ctx, d, info, rng):
        return pick_place.expert(ctx, d, info, rng, "mug", PLACE_Z, CARRY_Z, 0.0, RETREAT,
                                 mug_at_site(ctx, d), PLACE_TOL, SETTLE)
